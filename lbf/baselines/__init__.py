"""lbf.baselines"""
