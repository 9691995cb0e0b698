"""Policies: the interface, the VLA backends (house VLA, pi0.5, a remote server) and their
loader, the privileged scripted expert, demonstrations and training."""
