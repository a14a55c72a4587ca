"""FE model of a piezoelectric tube assembly, its modal reduction, and the SIL plant."""

__version__ = "0.1.0"
