# yaml-language-server: $schema=run.schema.json
# The inverse of a smile: from where the skin landmarks are in an observed expression
# (expression_targets_smile.csv: the bundled phantom's simulated smile, LPS mm), estimate how
# much each muscle of the smile group contracted, by least squares over the physics model.
# Writes runs/estimate_smile/simulation/estimate-smile/ (estimate.json with C_r, standard errors
# and residuals; residuals.csv; fitted_skin.vtp). Same from the command line, on any built model:
#   headmodel estimate runs/expression_smile/model configs/expression_targets_smile.csv
inputs:
  ct: ../sample_volumes/normal/ct
output: ../runs/estimate_smile
stages:
  decimate:
    target_faces: 10000
    # the bones keep their own detail (a target_faces alone would apply to every surface)
    surface_target_faces: {mandible: 20000, maxilla: 12000, teeth_upper: 6000, teeth_lower: 6000}
simulate:
  estimate:
    name: smile
    targets: expression_targets_smile.csv
    muscles: [zygomaticus_major_L, zygomaticus_major_R, levator_anguli_oris_L, levator_anguli_oris_R,
              zygomaticus_minor_L, zygomaticus_minor_R, risorius_L, risorius_R]
    jaw: []
