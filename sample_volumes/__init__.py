"""The synthetic anatomical head phantom (generator) and the bundled default phantom."""
