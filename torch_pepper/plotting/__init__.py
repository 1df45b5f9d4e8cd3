"""Every figure the tasks write, one module per figure family; matplotlib is imported only
when a figure is drawn."""

from .arm import draw_arm, plot_arm
from .bukin import plot_fig410
from .curves import COLORS, plot_curves, plot_latent_dims, plot_pairs, pyplot, results_table, save_figure

__all__ = [
    "COLORS",
    "draw_arm",
    "plot_arm",
    "plot_curves",
    "plot_fig410",
    "plot_latent_dims",
    "plot_pairs",
    "pyplot",
    "results_table",
    "save_figure",
]
