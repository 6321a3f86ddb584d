"""What the fork server of a command that simulates imports once for its workers: the simulator (numba, MuJoCo),
not pandas. ``velheal regen`` starts it first thing, so that these imports run beside its own of pandas and
pyarrow (to read and write the logs), on the other core, and the one worker forked from it simulates at once
(its step loop loaded from numba's disk cache in 0.03 s, ``velheal.jitcache``)."""

import gc

gc.disable()  # the imports make some 10^5 objects and no garbage: collecting through them costs time only

from velheal.sim import simulator  # noqa: F401

gc.freeze()  # what the imports made lives as long as the server and its workers: the collector skips it
gc.enable()  # for the workers forked from the server
