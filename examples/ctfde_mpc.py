"""Train and evaluate any algorithm of the run harness on UAVPathfindingEnv (configs: the repository's conf/).

    python examples/ctfde_mpc.py                                   # CTFDE-MPC, U6/V15, a few minutes
    python examples/ctfde_mpc.py algo=ctfde env.n_uavs=6 env.change_interval=15 seed=0
    python examples/ctfde_mpc.py algo=ifds_residual_search experiment=residual_search   # the README's main job
    python examples/ctfde_mpc.py algo=lookahead_distillation distill.sizes=[6,12,24]    # planner-guided
    python examples/ctfde_mpc.py algo=dec_ddpg seeds=[0,1,2]       # three seeds, mean +- std plot
    python examples/ctfde_mpc.py experiment=smoke                  # seconds
    python examples/ctfde_mpc.py experiment=paper                  # the paper's budget
    python examples/ctfde_mpc.py collector=multi                   # multi-process collection
    python examples/ctfde_mpc.py collector=ray                     # Ray actors (a local Ray, or collector.ray_address=host:port)
    python examples/ctfde_mpc.py resume=outputs/2026-12-13/10-00-00   # continue an interrupted run

Each seed's directory (``<run>/seed_<s>/``) gets the CSVLogger files (``scalars/**.csv``),
``learning_curve.png`` (and ``world_model.png`` for CTFDE-MPC: L_lambda, L_mu, mean N),
``checkpoint.pt`` (everything to resume), ``actor.pt`` (the policy for evaluation/deployment: the
actor of the best score on the validation instances) and ``actor_final.pt`` (the last actor).

SIGTERM (a scheduler, ``timeout``) or Ctrl-C stops the run at its next safe point: it writes the
checkpoint, prints ``stopped by SIGTERM at frame N; checkpoint at frame N; resume with
resume=<run dir>`` and exits with status 0 (SIGTERM) or 130 (SIGINT).
"""
import sys
from pathlib import Path

from torchrl_ctfde import stopping

stopping.install()  # first: a SIGTERM while torch is importing is a clean stop too

import hydra  # noqa: E402
from hydra.core.hydra_config import HydraConfig  # noqa: E402
from omegaconf import DictConfig, OmegaConf  # noqa: E402

from torchrl_ctfde.config import register_configs  # noqa: E402
from torchrl_ctfde.training import train_seeds  # noqa: E402
from torchrl_ctfde.training.ray_collection import CollectorWorkerLost  # noqa: E402

register_configs()


@hydra.main(config_path="../conf", config_name="ctfde_mpc", version_base="1.3")
def main(cfg: DictConfig) -> None:
    train_cfg = OmegaConf.to_object(cfg)  # validates every value before any work starts
    run_dir = Path(train_cfg.resume or train_cfg.output_dir or HydraConfig.get().runtime.output_dir)
    if train_cfg.resume and not run_dir.is_dir():
        raise ValueError(f"resume must be an existing run directory, got {train_cfg.resume!r}.")
    try:
        results = train_seeds(train_cfg, run_dir)
    except stopping.TrainingStopped as stop:
        print(stop.message(), file=sys.stderr, flush=True)
        sys.exit(stop.exit_status)
    except CollectorWorkerLost as lost:  # collector=ray: a worker died; the checkpoint is written
        print(lost, file=sys.stderr, flush=True)
        sys.exit(1)
    for seed, res in zip(train_cfg.seeds or [train_cfg.seed], results):
        print(
            f"{train_cfg.algo.name} seed {seed}: {res['frames']} frames in {res['wall_time']:.0f} s, "
            f"eval success {res['success']:.2f}, return {res['return']:.2f}, collisions {res['collisions']:.2f}"
        )
    print(f"run directory: {run_dir}")


if __name__ == "__main__":
    main()
