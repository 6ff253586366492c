# yaml-language-server: $schema=run.schema.json
# The CT route on the bundled phantom: DICOM folder in, skin and skull meshes out.
# Relative paths are relative to this file. Override any key with --set, e.g.
#   headmodel run configs/ct.yaml --set inputs.ct=/path/to/dicom --set output=runs/patient1
inputs:
  ct: ../sample_volumes/normal/ct
output: ../runs/ct
route: auto
stages:
  decimate:
    # by default the skin and cranium get 40 000 faces and the smaller parts their own targets
    # (mandible 20 000, maxilla 12 000, teeth 6 000 per arch); a target_faces given here (or with
    # --set stages.decimate.target_faces=N) applies to every surface, unless surface_target_faces
    # names it: e.g. surface_target_faces: {mandible: 30000}
    adaptive: landmarks
  export_meshes:
    formats: [stl]
