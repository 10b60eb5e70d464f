"""Evaluation: benchmark datasets (research data from a data root, never shipped), Princeton-protocol
errors and MIPS, the benchmarks, generated shapes, the virtual depth scanner and the generated walk.
The top of the package: nothing in the library imports it, except the command line and the demo."""
