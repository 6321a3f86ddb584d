"""What the fork server of a comparison's worker processes imports once for them (``velheal compare
--workers N``, started by the command line): the comparison's modules (the estimators, their figures), so
that each worker forked from the server starts with them instead of importing them itself (1.5 s of CPU
each). The estimators' kernels are not loaded here: measured, loading them in the server delayed the first
jobs by 1 s and saved none of their time."""

import gc

gc.disable()  # the imports make some 10^5 objects and no garbage: collecting through them costs time only

from . import compare  # noqa: F401

gc.freeze()  # what the imports made lives as long as the server and its workers: the collector skips it
gc.enable()  # for the workers forked from the server
