"""The package's version, in a leaf module: the root package and the runtime both import it from here."""

__version__ = "0.1.0"
