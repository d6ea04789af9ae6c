"""The output document of identification: ``payload.toml`` (docs/identify.md) and a URDF snippet."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from virtualskin.files import atomic_write_text
from virtualskin.models.inertia import Payload, inertia_about_origin
from virtualskin.models.tables import plain
from virtualskin.pipeline.identify.identification import Identification
from virtualskin.pipeline.identify.segments import SegmentIdentification


def urdf_snippet(payload: Payload, name: str = "payload") -> str:
    """A URDF fixed joint and link that add ``payload`` to its link (inertial about the CoM;
    a body held by two links goes on the first: a URDF tree holds it on one parent)."""
    ixx, iyy, izz, ixy, ixz, iyz = payload.inertia
    cx, cy, cz = payload.com
    return (
        f'<joint name="{name}_joint" type="fixed">\n'
        f'  <parent link="{payload.link}"/>\n'
        f'  <child link="{name}"/>\n'
        f'  <origin xyz="0 0 0" rpy="0 0 0"/>\n'
        f'</joint>\n'
        f'<link name="{name}">\n'
        f'  <inertial>\n'
        f'    <origin xyz="{cx:.6g} {cy:.6g} {cz:.6g}" rpy="0 0 0"/>\n'
        f'    <mass value="{payload.mass:.6g}"/>\n'
        f'    <inertia ixx="{ixx:.6g}" ixy="{ixy:.6g}" ixz="{ixz:.6g}" '
        f'iyy="{iyy:.6g}" iyz="{iyz:.6g}" izz="{izz:.6g}"/>\n'
        f'  </inertial>\n'
        f'</link>\n'
    )


def payload_errors(estimate: Identification, truth: Payload) -> dict[str, Any]:
    """Errors against a known payload: mass [kg and %], CoM [m], inertia about CoM and origin [%]."""
    truth_params = truth.params()
    est_o = inertia_about_origin(estimate.params)
    truth_o = inertia_about_origin(truth_params)
    est_c = np.array(estimate.payload.inertia)
    truth_c = np.array(truth.inertia)
    return {
        "link_correct": estimate.payload.link == truth.link,
        "mass_error": estimate.payload.mass - truth.mass,
        "mass_error_percent": 100 * (estimate.payload.mass - truth.mass) / truth.mass,
        "com_error": float(np.linalg.norm(np.array(estimate.payload.com) - np.array(truth.com))),
        "inertia_diag_error_percent": list(100 * (est_c[:3] - truth_c[:3]) / truth_c[:3]),
        "inertia_origin_diag_error_percent": list(100 * (est_o[:3] - truth_o[:3]) / truth_o[:3]),
    }


def identification_document(result: Identification, *, dataset: str = "", baseline: str | None = None,
                            truth: Payload | None = None, urdf_name: str = "payload") -> dict[str, Any]:
    """The ``payload.toml`` document as a dict (see docs/identify.md for every field)."""
    pay = result.payload
    doc: dict[str, Any] = {
        "link": pay.link,
        "mass": pay.mass,
        "com": list(pay.com),
        "inertia": list(pay.inertia),
        "inertia_origin": list(inertia_about_origin(result.params)),
        "params": list(result.params),
        "method": result.method,
        "window": list(result.window),
        "condition_number": result.condition_number,
        "min_eig_pseudo_inertia": result.min_eig_pseudo_inertia,
        "heldout_rms_before": result.heldout_rms_before,
        "heldout_rms_after": result.heldout_rms_after,
        "heldout_reduction": result.heldout_reduction,
        "n_samples_fit": result.n_samples_fit,
        "n_samples_heldout": result.n_samples_heldout,
        "dataset": dataset,
        "baseline": baseline if baseline else "",
        "urdf": urdf_snippet(pay, urdf_name),
        "uncertainty": {
            "method": result.uncertainty_method,
            "mass": float(result.std["mass"][0]),
            "com": list(result.std["com"]),
            "inertia": list(result.std["inertia"]),
            "inertia_origin": list(result.std["inertia_origin"]),
            "params_ols": list(result.param_std_ols),
        },
        "heldout_groups": {f"{k}_before": v[0] for k, v in result.heldout_group_rms.items()}
        | {f"{k}_after": v[1] for k, v in result.heldout_group_rms.items()},
    }
    if result.links:
        doc["links"] = list(result.links)
    if result.biases:
        doc["biases"] = dict(result.biases)
    if result.selection is not None:
        sel = result.selection
        doc["selection"] = {
            "best": sel.best, "runner_up": sel.runner_up, "margin": sel.margin,
            "confidence": sel.confidence, "explained_best": sel.explained[sel.best],
            "explained_runner_up": sel.explained[sel.runner_up],
        }
    if truth is not None:
        doc["truth"] = {"link": truth.link, "mass": truth.mass, "com": list(truth.com),
                        "inertia": list(truth.inertia)} | payload_errors(result, truth)
    if result.notes:
        doc["notes"] = list(result.notes)
    return doc


def segments_document(segments: Sequence[SegmentIdentification]) -> dict[str, list[dict[str, Any]]]:
    """``[[segments]]`` (one table per identified segment: ``start``, ``end`` [s, dataset time],
    ``link``, ``mass``, ``com``, ``inertia`` as the top-level keys, ``condition_number``,
    ``explained_share``, ``load_n``, ``open_start``, ``open_end``) and ``[[refused]]`` (``start``,
    ``end``, ``reason``) of ``identify_segments``; empty lists are left out."""
    done: list[dict[str, Any]] = []
    refused: list[dict[str, Any]] = []
    for item in segments:
        seg = item.segment
        if item.identification is None:
            refused.append({"start": seg.start, "end": seg.end, "reason": item.refusal or ""}
                           | ({"condition_number": item.condition_number}
                              if np.isfinite(item.condition_number) else {}))
            continue
        pay = item.identification.payload
        done.append({"start": seg.start, "end": seg.end, "link": pay.link}
                    | ({"links": list(item.identification.links)} if item.identification.links else {})
                    | {"mass": pay.mass, "com": list(pay.com), "inertia": list(pay.inertia),
                       "inertia_origin": list(inertia_about_origin(item.identification.params)),
                       "condition_number": item.condition_number,
                       "explained_share": item.explained_share, "load_n": seg.load_n,
                       "open_start": seg.open_start, "open_end": seg.open_end})
    out: dict[str, list[dict[str, Any]]] = {}
    if done:
        out["segments"] = done
    if refused:
        out["refused"] = refused
    return out


def to_toml(document: Mapping[str, Any]) -> str:
    """``document`` (``identification_document``) as TOML text; the URDF snippet stays multi-line."""
    return tomli_w.dumps(plain(document), multiline_strings=True)


def write_document(path: str | Path, document: Mapping[str, Any]) -> None:
    """Write ``document`` to the TOML file ``path`` (atomically: all or nothing)."""
    atomic_write_text(Path(path), to_toml(document))
