# A cohort: the CT route over several subjects. Here the bundled phantom twice, once with
# coarser meshes; point `pattern.root` at a folder of DICOM folders for a real cohort.
#   headmodel batch configs/cohort.yaml [--jobs 2] [--executor dask]
base: ct.yaml
output: ../runs/cohort
subjects:
  - id: phantom
    inputs: {ct: ../sample_volumes/normal/ct, truth: ../sample_volumes/normal/truth}
  - id: phantom-coarse
    inputs: {ct: ../sample_volumes/normal/ct}
    set: [stages.decimate.target_faces=10000]
# pattern: {root: /data/cohort, input: ct}   # each sub-folder of /data/cohort is one subject
executor: {kind: local, jobs: 2}
