from .plots import plot_runs

__all__ = ['plot_runs']
