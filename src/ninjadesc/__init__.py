"""ninjadesc: content-concealing local descriptors (NinjaDesc, Ng et al., CVPR 2022).

Data flows one way (see docs/cli.md, package layout):
images → keypoints → patches → base descriptor → NinjaNet → NinjaDesc → sparse map → inversion.
"""

__version__ = "0.1.0"

# Bumped whenever a change makes earlier results incomparable; stored in every metrics.json and
# checkpoint, so a resumed bench recomputes (or refuses to resume) cells of another protocol.
# 2: MMA in native pixels, FPR95 negatives from the same sequence, BatchNorm statistics of stage 3
#    from the pairs once per step, stage 3 keeps its last epoch.
PROTOCOL_VERSION = 2
