"""The DVLO4D network (Section III of the paper)."""
