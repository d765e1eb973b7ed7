"""export package of lbf."""
