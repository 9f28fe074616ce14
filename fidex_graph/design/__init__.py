"""Designing an exoskeleton: where on an arm's links to put its boards so every joint is observed.

`design_layout` proposes one board per link for a bare robot (what `fidex design` runs) and
`evaluate_spec` scores a given layout on the same views. The steps live one per module: `settings`
(what the boards are sized for), `candidates` (where a board fits), `information` (what each board
tells in each view), `layout` (the choice). Imports the model, vision, graph and synthetic layers;
nothing imports it but the tools.
"""

from fidex_graph.design.information import Figures
from fidex_graph.design.layout import Design, design_layout, evaluate_spec
from fidex_graph.design.settings import DesignError, DesignSettings

__all__ = ["Design", "DesignError", "DesignSettings", "Figures", "design_layout", "evaluate_spec"]
