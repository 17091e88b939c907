"""vpsim's built-in scenes (scene .toml files and their meshes).

This folder installs as the package ``vpsim.scenes`` (see pyproject.toml), so that the scenes
ship in the wheel; vpsim reads them with ``importlib.resources``. ``vpsim scenes`` lists them.
"""
