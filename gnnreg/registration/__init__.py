"""gnnreg.registration"""
