"""lbf.inference"""
