"""gnnreg.baselines"""
