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
    target_faces: 40000
  export_meshes:
    formats: [stl]
