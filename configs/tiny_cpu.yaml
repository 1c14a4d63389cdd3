# No weights to fetch: scikit-image's Felzenszwalb regions and the project's tiny trained
# image-text model (13 concepts: cat, astronaut, coffee, rocket, ...). What `lsvdb demo` and
# the tests use; it finds those concepts in the synthetic scenes, nothing else.
#   lsvdb synth outputs/scene && lsvdb embed --settings configs/tiny_cpu.yaml \
#       --ply outputs/scene/scene.ply --data outputs/scene --out outputs/scene_run
masks:
  generator: felzenszwalb
  scale: 300
encoder: tiny
