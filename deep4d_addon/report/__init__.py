"""The report: the paper's Tables 1 and 2 for a capture and its model, with pictures (``report`` command)."""
