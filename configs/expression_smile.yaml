# yaml-language-server: $schema=run.schema.json
# A smile on the bundled phantom: the CT route builds the layered model, then the
# mass-spring model of eq. (1) animates it (2 s at 30 fps) into
# runs/expression_smile/simulation/expression-smile/ (frames.pvd, final_skin.vtp,
# landmarks.csv, png/expression.gif, before_after.png).
# Other expressions: --set simulate.expression.preset=surprise (anger, sadness), or give
# contractions (muscle or muscle kind -> C_r 0..1), action_units (AU12: 0.8) and a jaw motion.
inputs:
  ct: ../sample_volumes/normal/ct
output: ../runs/expression_smile
stages:
  decimate:
    target_faces: 10000   # a ~5 000-node skin: the physics runs faster than real time
    # the bones keep their own detail (a target_faces alone would apply to every surface)
    surface_target_faces: {mandible: 20000, maxilla: 12000, teeth_upper: 6000, teeth_lower: 6000}
simulate:
  expression:
    preset: smile
    duration_s: 2.0
    fps: 30
