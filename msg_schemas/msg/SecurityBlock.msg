# Application-layer signature of a CPM (docs/security.md): the LAST field of CpmRequest and
# CpmResponse. The signature (ECDSA P-256 / SHA-256, r || s) covers a domain tag, the sender
# id, generation_time, digest and the exact CDR bytes of the message before this block.

uint8 SIGNER_NONE = 0           # unsigned (security off): every other field empty
uint8 SIGNER_DIGEST = 1         # the signer's certificate named by its digest only
uint8 SIGNER_CERTIFICATE = 2    # the full certificate (sent at most once a second)

uint8 signer                    # SIGNER_*
uint8[] certificate             # the compact certificate (SIGNER_CERTIFICATE), else empty
uint8[] digest                  # HashedId8 of the certificate: 8 bytes (signed messages)
uint64 generation_time          # signing time, ns since the Unix epoch (sender's wall clock)
uint8[] signature               # 64 bytes r || s (signed messages)
