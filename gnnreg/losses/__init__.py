"""gnnreg.losses"""
