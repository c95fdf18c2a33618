"""The map service over the knowledge base: environments, robots, maps, map requests, the demo."""
