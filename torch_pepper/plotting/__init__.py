"""Every figure the tasks write, one module per figure family; matplotlib is imported only
when a figure is drawn."""

from .curves import COLORS, plot_curves, plot_latent_dims, plot_pairs, pyplot, results_table, save_figure

__all__ = ["COLORS", "plot_curves", "plot_latent_dims", "plot_pairs", "pyplot", "results_table", "save_figure"]
