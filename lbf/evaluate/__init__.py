"""lbf.evaluate"""
