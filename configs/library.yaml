# The whole library: python train.py library [--config configs/library.yaml]
# (paths relative to the working directory, else to the repository root; flags override).
demos: assets/demos          # directory of *.npz demonstration files (overrides each skill's data.demos)
out: outputs/skills          # <skill>.skill, <skill>.json, table_fig2.md, table_fig2.json
figures: outputs/figures     # skill_<skill>.png
log_dir: outputs/lightning_logs
seed: 0
engine: plain                # plain: Skill.fit; lightning: one Trainer per skill (TensorBoard logs)
skills:
  - configs/skills/grasp_top.yaml
  - configs/skills/grasp_side.yaml
  - configs/skills/translate.yaml
  - configs/skills/insert.yaml
  - configs/skills/drop.yaml
