"""The RoboEarth map service's knowledge base: a library that never imports Flask."""

__version__ = "0.1.0"
