"""data_gen package of lbf."""
