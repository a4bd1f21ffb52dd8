"""The zenoh adapter: sessions and their flags (:mod:`.session`), and the live twin service
(:mod:`.twin_service`, ``hqm twin``) that drives the core from the bus."""
