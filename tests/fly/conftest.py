"""Fixtures of the renderer tests: a pybullet client and a renderer of the module's ``scene``
fixture."""

import pybullet
import pytest

from vpsim.fly.sim.render import Renderer


@pytest.fixture(scope="module")
def client():
    cid = pybullet.connect(pybullet.DIRECT)
    yield cid
    pybullet.disconnect(cid)


@pytest.fixture(scope="module")
def renderer(client, scene):
    r = Renderer(client, scene, seed=0)
    yield r
    r.close()
