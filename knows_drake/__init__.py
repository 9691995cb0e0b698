"""knows-drake: the KNOWS safety filter for vision-language-action policies, on Drake.

Layering: `knows_drake.*` modules hold framework-free algorithms; `knows_drake.systems` holds
thin Drake LeafSystem adapters around them and `knows_drake.diagrams` the builders that wire them.
"""

__version__ = "0.1.0"
