"""Benchmark definitions: SafeLIBERO tasks, levels, episode layouts and the original-tree loader."""
