"""The service's named SPARQL queries, one ``.rq`` file each, loaded by name (see ``kb.queries``)."""
