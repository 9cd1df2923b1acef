# Evidence of one layer for the cells a CPM response answers (cells of the REQUEST's grid).
# Exactly one representation is filled, named by encoding:
#  ENCODING_FLOAT32: cell_index[K] (row-major request-grid indices, strictly increasing) and
#                    evidence[K * 2] (e_fg, e_bg) as float32. Exact.
#  ENCODING_COMPACT: compact = the byte string of gevbev_core.cpm.encoding (bitmap over the
#                    request's cells, quantised evidence, compressed). Its quantisation error
#                    is stated there. cell_index and evidence are empty.

uint8 ENCODING_FLOAT32 = 0
uint8 ENCODING_COMPACT = 1
uint8 encoding

uint32 num_cells         # K, answered cells (also for ENCODING_COMPACT)
uint32[] cell_index      # [K]
float32[] evidence       # [K * 2]
uint8[] compact          # compact byte string
