"""craternav.render"""
