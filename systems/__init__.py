"""Drake LeafSystem adapters around the framework-free algorithms in knows_drake."""
