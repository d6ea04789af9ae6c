"""The parameters of the locate stage and their choices."""

from __future__ import annotations

from dataclasses import asdict, dataclass

from virtualskin.errors import PipelineError

CONTACT_CHOICES = ("push", "pull")


GEOMETRY_CHOICES = ("ellipsoid", "mesh")


WEIGHT_CHOICES = ("noise", "uniform", "covariance")


LINE_CHOICES = ("wrench", "paper")


@dataclass(frozen=True)
class LocateParams:
    """Parameters of ``locate``.

    ``contact``: ``"push"`` (the crossing where the force enters the surface) or ``"pull"``.
    ``geometry``: ``"ellipsoid"`` (Eq. (10), closed form) or ``"mesh"`` (exact visual mesh).
    ``links``: links to search (names); empty: the robot's ``search_links``.
    ``min_force``: [N] below this |F| no location is attempted (NaN outputs, no link).
    ``weights``: ``"covariance"`` (default; ``line="wrench"`` with every foot sensed:
    generalized least squares with the rows' full covariance, ``covariance_weights``;
    elsewhere as ``"noise"``), ``"noise"`` (rows of the residual weighted by the inverse of
    their noise, estimated from the quiet samples, see ``row_scales``) or ``"uniform"``
    (the paper).
    ``quiet_force_n``: [N] samples with |F| below this are the quiet ones.
    ``weight_floor``: a row's noise is taken as at least this share of the median row's.
    ``line``: ``"wrench"`` (default: each link's 6-D wrench fitted to all nv rows, the line
    from it, see ``solve_wrenches``) or ``"paper"`` (Eq. (9): the line fitted to rows 3:nv
    with the force taken as known, ``solve_lines``).
    ``chunk``: samples processed at once (memory ∝ chunk · links · nv).
    """

    line: str = "wrench"
    contact: str = "push"
    geometry: str = "ellipsoid"
    links: tuple[str, ...] = ()
    min_force: float = 1.0
    weights: str = "covariance"
    quiet_force_n: float = 3.0
    weight_floor: float = 0.1
    chunk: int = 512

    def __post_init__(self) -> None:
        if self.contact not in CONTACT_CHOICES:
            raise PipelineError(f"contact '{self.contact}' is not one of: "
                                + ", ".join(CONTACT_CHOICES))
        if self.line not in LINE_CHOICES:
            raise PipelineError(f"locate line '{self.line}' is not one of: "
                                + ", ".join(LINE_CHOICES))
        if self.geometry not in GEOMETRY_CHOICES:
            raise PipelineError(f"geometry '{self.geometry}' is not one of: "
                                + ", ".join(GEOMETRY_CHOICES))
        if not self.min_force >= 0.0:
            raise PipelineError(f"min_force must be ≥ 0 N, got {self.min_force}")
        if self.weights not in WEIGHT_CHOICES:
            raise PipelineError(f"locate weights '{self.weights}' is not one of: "
                                + ", ".join(WEIGHT_CHOICES))
        if not 0.0 < self.weight_floor <= 1.0:
            raise PipelineError(f"weight_floor must be in (0, 1], got {self.weight_floor}")
        if self.chunk < 1:
            raise PipelineError(f"chunk must be ≥ 1, got {self.chunk}")
        object.__setattr__(self, "links", tuple(self.links))

    def to_dict(self) -> dict[str, object]:
        """JSON-ready parameters (``chunk`` left out: it does not change the result)."""
        out = asdict(self)
        out.pop("chunk")
        out["links"] = list(self.links)
        return out
