# A regular BEV grid in the frame named by the enclosing message's header.frame_id.
# Cell (row r, col c) has its centre at
#   x = origin_x + (c + 0.5) * resolution,  y = origin_y + (r + 0.5) * resolution.
# Cells are numbered row-major: index = r * width + c.

float32 resolution   # m, cell edge length (GevBEV evaluates at 0.4 m)
uint32 width         # cells along +x
uint32 height        # cells along +y
float32 origin_x     # m, x of the grid's lower-left corner (e.g. -50.0)
float32 origin_y     # m, y of the grid's lower-left corner (e.g. -50.0)
