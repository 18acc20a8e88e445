"""Clip shards (being split into one module per job; for now all of it is in :mod:`.format`)."""
from dvlo4d.data.shards.format import *  # noqa: F401,F403
