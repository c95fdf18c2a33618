"""The robot's side of the RoboEarth map service: :mod:`roboearth.client` (standard library only)."""
