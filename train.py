"""Train agent y's adaptive policy, then run the paper's test phase (its Algorithm 1).

    python train.py algo=adaptdqn                       # one run -> outputs/adaptdqn/<time>/
    python train.py -m algo=adaptpool_1,adaptdqn,rand   # a sweep -> outputs/multirun/<time>/
    python train.py --help                              # the config groups

The run folder receives the resolved config (.hydra/), TensorBoard events, a checkpoint where
something was trained, results.npz (total reward and theta_e per type, run and episode),
summary.json and figures (PNG at 200 dpi and PDF).
"""

import time

import hydra
from hydra.utils import instantiate
from omegaconf import DictConfig

from rp_torchrl.algos import build_run, check_policy
from rp_torchrl.cli import register_help
from rp_torchrl.evaluation import run_protocol
from rp_torchrl.run import finished_run, make_context, refuse_bad_config, resumable, save_outputs, sweep_job


register_help()  # train.py --help lists each option and the allowed values


@hydra.main(version_base="1.3", config_path="conf", config_name="config")
@sweep_job  # in a sweep, a failed job records why (failed.json) and the others go on
def main(cfg: DictConfig) -> dict:
    # Every component is built (and checked) before any work starts; a bad field stops the run here
    # with one line that names it (no traceback).
    with refuse_bad_config():
        if (done := finished_run(cfg)) is not None:  # a sweep run again: keep the jobs that finished
            return done
        spec, inference, protocol, partner = build_run(cfg)  # partner: what x really is (docs/partners.md)
        ctx = make_context(cfg)

    # SIGTERM / Ctrl-C: stop at the next checkpoint; resume=true in this folder continues from there
    with resumable(ctx):
        # Training phase: psi <- TRAINING(Theta_train)
        started = time.perf_counter()
        psi = check_policy(instantiate(cfg.algo.train, _partial_=True)(spec=spec, ctx=ctx))
        train_time = time.perf_counter() - started
        if hasattr(psi, "check_inference"):  # policies that read the inference module's output beyond theta_t
            psi.check_inference(inference)

        # Test phase: for each theta_test, run and episode e: theta_e <- INFERENCE(O), act with psi(., theta_e)
        results = run_protocol(psi, inference.to(ctx.device), spec, protocol, seed=cfg.seed, device=ctx.device,
                               progress_bar=ctx.progress_bar, log=ctx.log, cache_dir=ctx.cache_dir,
                               checkpoint_file=ctx.test_phase_file, resume=ctx.resume, stop=ctx.stop, partner=partner)
    summary = save_outputs(ctx, cfg.algo.name, results, extra={"algo": cfg.algo.name, "seed": cfg.seed,
                                                               "train_time_s": round(train_time, 2)}, cfg=cfg)
    ctx.close()
    return summary


if __name__ == "__main__":
    main()
