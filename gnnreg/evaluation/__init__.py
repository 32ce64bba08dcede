"""gnnreg.evaluation"""
