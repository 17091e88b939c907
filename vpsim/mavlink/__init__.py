"""MAVLink: mission files out and in (``mission``) and the simulated vehicle (``sitl``)."""
