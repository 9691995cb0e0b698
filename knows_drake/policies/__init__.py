"""Policies: the privileged scripted expert (and, later, the learned VLAs)."""
