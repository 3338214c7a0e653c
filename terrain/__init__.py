"""craternav.terrain"""
