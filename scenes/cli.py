def main(argv=None):
    print("craternav")
