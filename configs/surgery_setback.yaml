# yaml-language-server: $schema=run.schema.json
# A 6 mm mandibular setback (bilateral sagittal split: the tooth-bearing distal segment moves back,
# condyles and rami stay) on the prognathic phantom: the CT route builds the model, the soft tissue is
# meshed (voxel tets, cached) and solved by FEM, into
# runs/surgery_setback/simulation/surgery-setback_6mm/ (postop_skin.vtp with displacement_mm, the moved
# bone pieces, landmarks.csv with soft/hard ratios, profile_overlay.png, displacement_map.png).
# Make the phantom first:  headmodel phantom runs/prognathic --variant prognathic --ct-only
# Any CT:  --set inputs.ct=DIR ; other amounts:  --set simulate.surgery.setback_mm=9
# The mass-spring model instead (or beside it):  --set simulate.surgery.solver=mass-spring (both)
inputs:
  ct: ../runs/prognathic/ct
output: ../runs/surgery_setback
stages:
  decimate:
    target_faces: 10000
    # the bones keep their own detail (a target_faces alone would apply to every surface)
    surface_target_faces: {mandible: 20000, maxilla: 12000, teeth_upper: 6000, teeth_lower: 6000}
simulate:
  surgery:
    name: setback_6mm
    procedure: mandibular_setback
    setback_mm: 6.0
    solver: fem
