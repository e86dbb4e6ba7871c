"""The control core: the control law at the joint rate, who drives (modes), safety, timing and
the device interface the simulation and the hardware both implement."""
