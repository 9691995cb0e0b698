"""KNOWS attention: one head's action-query x vision-key attention recomputed from hooked layer
inputs (extraction), and the attention-based target estimator."""
