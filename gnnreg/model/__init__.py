"""gnnreg.model"""
