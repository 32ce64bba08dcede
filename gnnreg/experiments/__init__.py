"""gnnreg.experiments"""
