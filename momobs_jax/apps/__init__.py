"""Applications at the edge (imported by nothing in the library): the `momobs` command line,
the demo report and the plots.
"""
