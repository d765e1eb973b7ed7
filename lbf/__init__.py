"""lbf: learning-based filtering of Monte Carlo rendering noise.

Importing ``lbf`` needs neither Mitsuba nor torch.
"""
__version__ = "0.1.0"
