"""headmodel's engine: configuration, data objects, stage contract, planner, runner, CLI.

No image or mesh processing lives here; stages are found through the registry.
"""

__version__ = "0.1.0"
