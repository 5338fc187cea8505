"""`solver-node farm`: batch mode spread over a Ray cluster, chunk by chunk, with batch mode's exact output.

chunks: frame ranges of each input and where their results live; worker: the Ray actor that solves them;
driver: scheduling, retries, progress and assembly. Ray is imported only inside these modules' functions,
so `solver-node online` and `batch` run on machines without it.
"""
