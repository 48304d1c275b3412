"""``python -m aortaiga``: the command line (:func:`aortaiga.cli.run`)."""

from .cli import run

if __name__ == "__main__":
    run()
