"""Pre-train the GVM and the GLC (the paper's Sec. IV) and write their checkpoint, per vehicle.

    python launch/pretrain.py                                   # tesla_model3, plant dynamic
    python launch/pretrain.py -m vehicle=tesla_model3,toyota_prius,ford_mustang
    python launch/pretrain.py vehicle=toyota_prius plant=commonroad_mb controller.variant=paper

It composes the same config as launch/run.py (controller=glc is forced), so the checkpoint lands
where ``controller=glc`` looks for it (``controller.checkpoint=auto``: ``$GLC_CACHE_DIR/checkpoints``,
the file name carries the variant, the vehicle, the plant and a hash of every setting the
pre-training depends on). ``+force=true`` pre-trains again over an existing file. Prints the path.
``main`` returns the GVM's one-step position RMSE (m) on the pre-training transitions.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

_ROOT = Path(__file__).resolve().parents[1]
if str(_ROOT) not in sys.path:
    sys.path.insert(0, str(_ROOT))

import hydra  # noqa: E402
import torch  # noqa: E402
from omegaconf import DictConfig, open_dict  # noqa: E402

import glc_torchrl.config  # noqa: E402,F401  (registers the structured configs)
from envs.builders import (  # noqa: E402
    glc_checkpoint_path, make_glc_learner, make_perturbed_params, make_plant, make_vehicle,
)
from envs.run_checks import check_run_config  # noqa: E402
from glc_torchrl.results import write_results_json  # noqa: E402
from launch.run import isolated_job, job_context, job_failed  # noqa: E402


def pretrain(cfg: DictConfig, force: bool = False) -> dict:
    """Write (or, with ``force``, rewrite) the checkpoint of ``cfg``; returns a summary dict."""
    if cfg.controller.name != "glc":
        raise ValueError(f"pretrain: controller must be glc, got {cfg.controller.name!r} (use controller=glc)")
    check_run_config(cfg)
    torch.set_num_threads(max(1, int(cfg.run.num_threads)))
    vehicle = make_vehicle(cfg.vehicle)
    plant = make_plant(cfg.plant)
    nominal = make_perturbed_params(vehicle, "none", 1)
    path = glc_checkpoint_path(cfg.controller, nominal, plant.name, cfg.env.dt_s, cfg.vehicle.name)
    if path is None:
        raise ValueError("pretrain: controller.checkpoint=none writes no file; use auto or a path")
    if force and path.is_file():
        path.unlink()
    t0 = time.perf_counter()
    learner, settings, info = make_glc_learner(cfg.controller, plant, nominal, cfg.env.dt_s,
                                               vehicle_name=cfg.vehicle.name)
    return {"checkpoint": info["checkpoint"], "source": info["source"], "vehicle": cfg.vehicle.name,
            "plant": plant.name, "variant": settings["variant"], "wall_s": time.perf_counter() - t0}


@hydra.main(version_base=None, config_path="../conf", config_name="pretrain")
def main(cfg: DictConfig) -> float:
    with open_dict(cfg):
        force = bool(cfg.get("force", False))
    out_dir, in_sweep, label = job_context()

    def work() -> float:
        return pretrain_job(cfg, force, out_dir, in_sweep, label)

    return isolated_job(work, out_dir, label) if in_sweep else work()


def pretrain_job(cfg: DictConfig, force: bool, out_dir: str, in_sweep: bool, label: str) -> float:
    """``pretrain`` as a Hydra job: a failure is one line and failure.json (``job_failed``); in a
    sweep it returns NaN so the other jobs go on (``glc_torchrl.results.SweepSummary`` names it)."""
    try:
        res = pretrain(cfg, force=force)
    except Exception as e:  # noqa: BLE001
        return job_failed(e, out_dir, in_sweep=in_sweep, job_label=label)
    write_results_json(Path(out_dir) / "pretrain.json", res)
    print(f"{res['variant']} GVM+GLC for {res['vehicle']} on {res['plant']}: {res['source']} in "
          f"{res['wall_s']:.1f} s -> {res['checkpoint']}")
    return float(res["wall_s"])


if __name__ == "__main__":
    main()
