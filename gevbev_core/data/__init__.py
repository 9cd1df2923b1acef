"""Data: typed frames, dataset readers and writers, the synthetic OPV2V-format world."""
