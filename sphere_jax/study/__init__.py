"""Studies: every variant x seed trained and evaluated as its own resumable workdir, then tabled.

  python -m sphere_jax.cli.study --config configs/synthetic.py --vary loss=l1,l2,hyperbolic_l2 \
      --seeds 3 --out studies/loss [--config.train.num_steps=1200] [--one_at_a_time] [--extend]

Flags:
  --config FILE[:ARG]  the base config, as train.py takes it; its `--config.KEY=V` overrides
                     are fixed overrides of every run (e.g. a shorter budget).
  --vary KEY=V1,V2   a switch and its values; KEY is a config path (`model.grid`) or an alias
                     (plan.ALIASES: the switch names of config/variants.py, then nside, width,
                     steps, lr, batch). Several --vary form a grid; with
                     --one_at_a_time they form rows that each change one switch from the base.
  --seeds N | 1,5,7  seeds per variant (N: seeds 1..N), passed as --config.seed.
  --eval_split NAME:KEY=V[;KEY=V]   evaluate every run on another test set too (its workdir's
                     config with these overrides, e.g. the hard synthetic split).
  --extend           add runs (values, seeds, splits) to an existing study.
  --table_only       rewrite the tables from the runs on disk, run nothing.

Layout of --out: study.json (the plan), study.lock, <variant>/seed<k>/ (a train.py workdir plus
study_run.json and the subprocess logs), table.md, table.json, study.png. Each run is a
`train.py` then an `evaluate.py` subprocess (`execute`); a study killed at any point (kill -9
of its process group) continues where it stopped when re-invoked with the same arguments, and
its table is computed only from the runs' own metrics.json files (`table`).

A fork's loss joins a study by registering it in `sphere_jax.losses` (`@losses.register`) and
naming it: `--vary loss=hyperbolic_l2,my_loss`.
"""
