"""DAQ drivers for the bridge daemon. ``base.DaqDriver`` is the interface a driver implements."""
