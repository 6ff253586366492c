"""headmodel's processing stages, grouped by domain.

Importing this package registers every built-in stage with
:data:`pipeline.stage.registry` (the engine loads it through
:func:`pipeline.stage.load_stages`, never directly).
"""

from stages.ceph import cephalometry  # noqa: F401
from stages.ceph import fit as ceph_fit  # noqa: F401
from stages.ct import decimate, segment, surface  # noqa: F401
from stages.io import ceph_files, dicom, model_files, photo_files, scan_files, simulation_files  # noqa: F401
from stages.model import assemble, fit  # noqa: F401
from stages.photo import fit as photo_fit  # noqa: F401
from stages.report import render, truth  # noqa: F401
from stages.scan import fit as scan_fit  # noqa: F401
from stages.simulate import estimate, expression, surgery  # noqa: F401
