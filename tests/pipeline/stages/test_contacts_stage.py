"""The contacts stage's place in the registry and its output through the stage cache."""

from __future__ import annotations

import numpy as np
import pytest

from virtualskin.errors import PipelineError
from virtualskin.pipeline import cache
from virtualskin.pipeline.stages import registry
from virtualskin.pipeline.stages.contacts import Contacts, ContactsParams


def _contacts(n, p, k, seed=0):
    rng = np.random.default_rng(seed)
    return Contacts(("a", "b", "c"), rng.integers(0, k + 1, n), rng.random(n) < 0.5,
                    rng.normal(size=(n, k + 1)), rng.integers(-1, 3, (n, p, k)),
                    rng.normal(size=(n, p)), rng.normal(size=(n, p, k, 3)),
                    rng.normal(size=(n, p, k, 3)), rng.normal(size=(n, p, k, 3)),
                    rng.random((n, p)) < 0.5, 12.5)


@pytest.mark.parametrize(("p", "k"), [(0, 1), (0, 2), (4, 2), (3, 3)])
def test_cache_round_trips_contacts(p, k):
    value = _contacts(7, p, k)
    frame, description = cache.encode(value)
    back = cache.decode(Contacts, frame, description)
    for name in ("count", "tested", "chi2", "hyp_links", "hyp_chi2", "hyp_force",
                 "hyp_point_world", "hyp_point_link", "hyp_separable"):
        a, b = getattr(value, name), getattr(back, name)
        assert a.shape == b.shape and a.dtype == b.dtype, name
        assert np.array_equal(a, b), name
    assert back.links == value.links and back.penalty == value.penalty
    assert back.max_contacts == k


def test_every_variant_has_contacts_between_locate_and_track():
    for name, graph in registry.VARIANTS.items():
        stages = registry.check_variant(name)
        assert graph.index("locate") < graph.index("contacts") < graph.index("track"), name
        assert registry.provider(name, "contacts").name == "contacts"
        assert "contacts" in registry.STAGES["track"].inputs
        assert stages


def test_bad_parameters_name_the_valid_range():
    with pytest.raises(PipelineError, match=r"1\.\.3"):
        ContactsParams(max_contacts=4)
    with pytest.raises(PipelineError, match="penalty"):
        ContactsParams(penalty=-1.0)
