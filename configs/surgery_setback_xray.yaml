# yaml-language-server: $schema=run.schema.json
# The 6 mm mandibular setback of surgery_setback.yaml on a model built from X-rays (the paper's
# surgery case was built this way): lateral + PA cephalograms with their landmarks and a
# frontal photo of the prognathic phantom -> 3D cephalometry -> fitted template -> FEM.
# Make the phantom first (with its cephalograms and photos):
#   headmodel phantom runs/prognathic --variant prognathic
inputs:
  cephalograms:
    lateral: ../runs/prognathic/ceph/lateral.png
    lateral_landmarks: ../runs/prognathic/ceph/lateral_landmarks.csv
    lateral_geometry: ../runs/prognathic/ceph/lateral.json
    pa: ../runs/prognathic/ceph/pa.png
    pa_landmarks: ../runs/prognathic/ceph/pa_landmarks.csv
    pa_geometry: ../runs/prognathic/ceph/pa.json
  photos:
    frontal: ../runs/prognathic/photos/frontal.png
    frontal_points: ../runs/prognathic/photos/frontal.json
output: ../runs/surgery_setback_xray
route: ceph_photo
stages:
  simulate_surgery:
    # the fitted teeth meet in occlusion (4 landmarks place them) and the set-back lower incisors
    # come 1.1 mm into the upper ones (the CT model's teeth overlap that much before the move already)
    on_collision: warn
simulate:
  surgery:
    name: setback_6mm
    procedure: mandibular_setback
    setback_mm: 6.0
    solver: fem
