# Perception settings for a twin whose cut attachments lay their liver bed over the fossa
# (config/sim.yaml `cut.liver_bed: fossa`; docs/sim.md): the builtin segmentation weights
# trained on that twin (perception/weights/seg_unet_fossa.json says how). Use it as the sim
# backend's `perception_config` with `--perception builtin`; docs/status.md (fifteenth
# session) gives the recipe and what it measured.
segmentation:
  type: builtin
  options:
    weights: perception/weights/seg_unet_fossa.pt
