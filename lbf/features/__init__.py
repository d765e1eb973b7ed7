"""lbf.features"""
