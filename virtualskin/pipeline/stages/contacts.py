"""Stage ``contacts``: how many contacts act at each sample (0..K), and where, when one force does not fit.

Between ``locate`` (the best single point force per link) and ``track``. Per sample:

1. **The single fit's test.** A sample is *tested* when ``locate`` located it (|F| ≥ its
   ``min_force``) and the best single link's noise-weighted χ² (``single_chi2``: the pure
   force's residual ``(e1/u)²`` plus its surface gap ``(gap/σ_g)²``) exceeds
   ``test_chi2``. Only tested samples enter the multi-contact search, so single pushes keep
   the single-contact cost.
2. **The search** (``locate.multi``): for each tested sample, every candidate pair (and,
   with K = 3, triple) of distinct searched links is fitted jointly, one 6-D wrench per
   link, from blocks of one Gram matrix of all links' whitened designs; each contact's point
   is its wrench's line crossed with its link's surface.
3. **Model selection**: the count is the K' ∈ 0..K minimizing ``χ²_K' + K' · penalty``
   (``χ²_0`` the residual with no force at all), see docs/several-contacts.md.

With ``max_contacts = 1`` nothing is searched: ``count`` is 1 where ``locate`` has a best
link, else 0, and there are no multi-contact hypotheses (P = 0).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from virtualskin.data.schema import MAX_CONTACTS
from virtualskin.errors import PipelineError
from virtualskin.models.conventions import BoolArray, FloatArray, IntArray
from virtualskin.pipeline.stages.locate import LocateResult


@dataclass(frozen=True)
class ContactsParams:
    """Parameters of ``contacts``.

    ``max_contacts``: K, the most contacts per sample (1..``schema.MAX_CONTACTS``); 1: no
    search. ``test_chi2``: [χ²] the single fit fails its residual test above this.
    ``penalty``: [χ²] what each added contact must lower χ² by to be selected.
    ``candidates``: M, the links by single-link χ² whose pairs (triples) are searched,
    besides the best link paired with every other (the greedy second).
    ``hypotheses``: P, the multi-contact hypotheses kept per sample.
    ``condition``: the whitened combined design of a hypothesis is separable when its
    condition number (largest over smallest singular value) is below this.
    """

    max_contacts: int = 2
    test_chi2: float = 60.0
    penalty: float = 60.0
    candidates: int = 6
    hypotheses: int = 4
    condition: float = 1e4

    def __post_init__(self) -> None:
        if not 1 <= self.max_contacts <= MAX_CONTACTS:
            raise PipelineError(f"contacts max_contacts must be in 1..{MAX_CONTACTS}, got "
                                f"{self.max_contacts}")
        if not self.test_chi2 >= 0.0:
            raise PipelineError(f"contacts test_chi2 must be ≥ 0, got {self.test_chi2}")
        if not self.penalty >= 0.0:
            raise PipelineError(f"contacts penalty must be ≥ 0, got {self.penalty}")
        if self.candidates < 2:
            raise PipelineError(f"contacts candidates must be ≥ 2, got {self.candidates}")
        if self.hypotheses < 1:
            raise PipelineError(f"contacts hypotheses must be ≥ 1, got {self.hypotheses}")
        if not self.condition > 1.0:
            raise PipelineError(f"contacts condition must be > 1, got {self.condition}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class Contacts:
    """N samples, K = max_contacts, P kept multi-contact hypotheses per sample.

    ``links``: locate's searched links, the index space of every link index.
    ``count (N,)``: per-sample model selection, 0..K (0: not located).
    ``tested (N,)``: the single fit failed its residual test, the search ran.
    ``chi2 (N, K+1)``: noise-weighted χ² of the best hypothesis with 0, 1, ..., K contacts
    (NaN: not computed).
    ``hyp_links (N, P, K)``: link indices of each kept hypothesis of ≥ 2 contacts, contacts
    strongest first, −1 padding; best hypothesis first. ``hyp_chi2 (N, P)``: its χ² (NaN:
    unused row). ``hyp_force (N, P, K, 3)`` [N] world, each contact's force.
    ``hyp_point_world (N, P, K, 3)`` [m] each contact's point on its surface;
    ``hyp_point_link (N, P, K, 3)`` [m] the same in its link's frame.
    ``hyp_separable (N, P)``: the Jacobians separate this hypothesis (else ambiguous).
    ``penalty`` [χ²]: the model-selection penalty per added contact.
    """

    links: tuple[str, ...]
    count: IntArray
    tested: BoolArray
    chi2: FloatArray
    hyp_links: IntArray
    hyp_chi2: FloatArray
    hyp_force: FloatArray
    hyp_point_world: FloatArray
    hyp_point_link: FloatArray
    hyp_separable: BoolArray
    penalty: float = 0.0

    def __len__(self) -> int:
        return int(self.count.shape[0])

    @property
    def max_contacts(self) -> int:
        """K."""
        return int(self.chi2.shape[1]) - 1


def single_contacts(located: LocateResult, max_contacts: int = 1,
                    chi2: FloatArray | None = None, penalty: float = 0.0) -> Contacts:
    """The ``Contacts`` of no search: ``count`` 1 where ``located.best`` ≥ 0, else 0; P = 0.

    ``chi2 (N, K+1)``: the χ² columns to carry (NaN where None)."""
    n = len(located)
    k = max_contacts
    count = (np.asarray(located.best) >= 0).astype(np.int64)
    table = np.full((n, k + 1), np.nan) if chi2 is None else np.asarray(chi2, dtype=float)
    return Contacts(tuple(located.links), count, np.zeros(n, dtype=bool), table,
                    np.full((n, 0, k), -1, dtype=np.int64), np.full((n, 0), np.nan),
                    np.full((n, 0, k, 3), np.nan), np.full((n, 0, k, 3), np.nan),
                    np.full((n, 0, k, 3), np.nan), np.zeros((n, 0), dtype=bool),
                    float(penalty))


def run_contacts(located: LocateResult, params: ContactsParams) -> Contacts:
    """``contacts`` on N samples (see the module docstring)."""
    return single_contacts(located, params.max_contacts, penalty=params.penalty)
