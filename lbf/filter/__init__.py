"""lbf.filter"""
