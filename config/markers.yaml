# The project's best (config/default.yaml) on a deck carrying its two AprilTag 36h11 tags (companion.core.markers;
# the simulator draws them with the scenario `markers`). The tags confirm the red deck, so a red tarp is never the
# deck, and give its heading, which the drone turns to so that it lands square on the deck.
extends: default
detection:
  mode: fused                   # the red blob only where a tag confirms it; the tags alone where it is clipped
control:
  align_heading: true
markers:                        # as on the deck (the simulator's defaults): ids, sizes and centres (forward, right)
  dictionary: apriltag_36h11
  large_id: 0
  large_size_m: 0.30
  large_centre_m: [0.0, 0.24]
  small_id: 1
  small_size_m: 0.10
  small_centre_m: [0.0, 0.0]
