"""craternav.scenes"""
