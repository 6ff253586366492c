"""headmodel's processing stages, grouped by domain (``io``, ``ct``, ``ceph``, ``photo``, ``scan``,
``mesh``, ``model``, ``physics``, ``simulate``, ``report``).

Importing this package imports nothing else: the engine registers the built-in stages by importing
the modules listed in :data:`pipeline.stage.BUILTIN_STAGE_MODULES` when it first needs the registry
(:func:`pipeline.stage.load_stages`), so that a helper module (``stages.model.landmarks``) loads
only what it uses.
"""
