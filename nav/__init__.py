"""craternav.nav"""
