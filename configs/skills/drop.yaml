# Skill 'drop' (O_a = {o, b2}, F_a = {}, TP_a = {b2, r}; o in hand (top grasp) -> into b2).
#   python train.py fit --config configs/skills/drop.yaml
# `python train.py library` reads the data and model sections and trainer.max_epochs of this file.
seed_everything: 0
data:
  skill: drop
  demos: assets/demos/drop.npz     # a .npz file, or a directory of them (skill found by name)
  objects: [o, b2]
  free_parameters: []
  frames: [b2, r]                # a list, "all" (O_a + F_a + r) or "auto" (held-out likelihood, choose_frames)
  frame_folds: 3                    # cross-validation folds of frames: auto
  subsample: 10                     # EM sees every 10th step (50 Hz -> 5 Hz; the dynamics use the full rate)
model:
  out: outputs/skills/drop.skill
  figure: outputs/figures/skill_drop.png
  candidates: [3, 4, 5, 6, 7, 8, 9, 10, 11, 12]   # K by BIC (the paper reports K_a = 8-18)
  init: time                        # time-based start (deterministic); kmeans uses restarts and the seed
  restarts: 1
  tol: 1.0e-3                       # EM convergence: change of mean log-likelihood per sample (nats)
  ridge:                            # TP-GMM covariance ridge (m^2, rad^2, m^2): 1 mm, 0.57 deg, 1 mm
    position: 1.0e-6
    orientation: 1.0e-4
    gripper: 1.0e-6
  condition_regularization:         # precondition/effect Gaussians: ridge (3.2 mm, 1.8 deg) + shrinkage
    position: 1.0e-5
    orientation: 1.0e-3
    shrinkage: 0.1
trainer:
  max_epochs: 100                   # one epoch = one EM iteration; early stop on convergence
  logger:
    class_path: lightning.pytorch.loggers.TensorBoardLogger
    init_args:
      save_dir: outputs/lightning_logs
      name: drop
