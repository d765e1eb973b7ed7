"""train package of lbf."""
