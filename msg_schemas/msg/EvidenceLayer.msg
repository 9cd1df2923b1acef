# One layer (road surface or objects) of an evidential BEV map, in the frame of the
# enclosing EvidentialMap's header.frame_id (REP-103, x forward, y left, z up).
#
# Continuous part: N centre points, each with Dirichlet evidence for {foreground, background}
# and an axis-aligned Gaussian per class. Evidence at ANY point x (GevBEV):
#   e_k(x) = sum_{|x - c| < nu} o_k(c) * exp(-0.5 * ((dx / sx_k)^2 + (dy / sy_k)^2))
# alpha_k = e_k + 1, S = sum alpha, p_k = alpha_k / S, u = 2 / S.
# Raster part: M observed cells of the map's grid with the evidence drawn at the cell centres.
# A cell that is absent is unobserved (u = 1): no guess is made there.

uint8 LAYER_ROAD = 0
uint8 LAYER_OBJECT = 1
uint8 layer              # LAYER_ROAD or LAYER_OBJECT

float32 nu               # m, maximum distribution range of a centre's Gaussian
float32[] centers_xy     # [N * 2] m, centre positions (x0, y0, x1, y1, ...)
float32[] evidence       # [N * 2] centre evidence (o_fg, o_bg), >= 0, dimensionless
float32[] sigmas         # [N * 4] m, Gaussian standard deviations (sx_fg, sy_fg, sx_bg, sy_bg),
                         # sigma_0 already added; empty when the model has no Gaussian spread
                         # (EviBEV, BEV variants), then the evidence only holds at the centres

uint32[] cell_index      # [M] row-major grid indices of observed cells, strictly increasing
float32[] cell_evidence  # [M * 2] evidence (e_fg, e_bg) drawn at those cell centres
