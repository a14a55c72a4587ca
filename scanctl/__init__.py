"""scanctl: controller runtime for piezoelectric tube scanners."""

__version__ = "0.1.0"
