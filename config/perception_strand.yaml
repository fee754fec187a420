# Perception settings for the twin whose cut attachments lay a disc of liver bed where each
# strand was cut (config/sim.yaml `cut.liver_bed: strand`, the default until the eighteenth
# session; docs/sim.md): the builtin segmentation weights trained on that twin
# (perception/weights/seg_unet_strand.json says how). Use it as the sim backend's
# `perception_config` with `--perception builtin`; the default weights (perception/weights/
# seg_unet.pt) are the fossa twin's, and the sim backend refuses them on a strand twin.
segmentation:
  type: builtin
  options:
    weights: perception/weights/seg_unet_strand.pt
