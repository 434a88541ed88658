"""Experiments on the shipped default: scenes for planning, Table 1, Fig. 3 heatmaps, validation
sweeps in simulation. These modules glue the library to the simulator and may import it."""
