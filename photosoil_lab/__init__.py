"""PhotoSoil Lab: acquisition service for triaxial tests with photogrammetric volume."""
__version__ = "0.1.0"
