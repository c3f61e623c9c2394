# The paper's ScanNet v2 settings (SeMLaPS, "Implementation Details"), one section per
# command. `semlaps <command> --config scannet` starts from these; options given on the
# command line win. Paths (scans, split lists, output folders) are always the user's own.
# A section's `mapper` holds pipeline settings (MapperConfig), the rest are the command's
# options, spelt as on the command line with - as _.
commands:
  train-lpn:
    size: 480x640           # ScanNet's depth resolution
    views: 3                # N
    step: 20                # frames between sampled views
    window: 80
    aux: 0.2                # weight of the single-view auxiliary loss
    lr: 1.0e-4              # Adam, one-cycle schedule
    epochs: 20
    batch_size: 8
    backbone: large

  make-segments:
    recipe: mesh            # QPOS on each scene's vh_clean_2 mesh, fused probabilities moved to it
    k: 64
    snapshots: 1
    mapper:
      key_every: 20
      key_move_m: 0.0       # no extra key-frames on fast motion: the paper's fixed spacing
      key_turn_deg: 0.0
      segment_size: 60.0
      segconv: false        # the training data is the input of SegConvNet, not its output

  train-segconv:
    k: 64
    lr: 5.0e-4              # Adam, one-cycle schedule
    epochs: 100
    batch_size: 12

  eval-scannet:
    mapper:
      key_every: 20         # key-frames every 20 frames, as in the paper's evaluation
      key_move_m: 0.0       # and no others
      key_turn_deg: 0.0
      segment_size: 60.0
