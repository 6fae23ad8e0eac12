"""coflex: the command-line entry point over the project's packages (plant, ...)."""

__version__ = "0.1.0"
