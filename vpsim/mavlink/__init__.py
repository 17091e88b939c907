"""MAVLink: mission items (``items``), geodesy (``geodesy``), mission files (``files``), plan
export (``export``), mission replay and import (``replay``, ``importer``), the simulated vehicle
(the ``sitl`` package) and the wing's numbers (``constants``)."""
