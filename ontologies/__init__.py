"""The service's Turtle files: its vocabulary, the SRDL axioms used for reasoning, SHACL shapes."""
