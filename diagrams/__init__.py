"""Diagram builders that wire knows_drake.systems together."""
