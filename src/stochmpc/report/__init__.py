from .plots import plot_robots, plot_runs, plot_tracking

__all__ = ["plot_runs", "plot_tracking", "plot_robots"]
