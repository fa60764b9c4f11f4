# hwm pipeline: Diverse Maze (paper §4.3 and appendix) and Push-T (§4.2). Stage params default to
# the paper's values in each stage module's Params; profiles scale them down for CPUs. One family
# alone: `hwm run --only report` (maze) or `--only pusht_report` (`make all FAMILY=maze|pusht`).
# This file is trusted code: every `entry` is imported and run.
# Stage fields (workers/spec.py): entry, deps, params, matrix, outs, resources, timeout, publish
# (the CLI copies the finished artifact there) and partial_inputs (`hwm report` may build the stage
# from the inputs stored so far; its Params field `expected_inputs` then gets the planned points).
version: 1
description: Hierarchical Planning with Latent World Models -- Diverse Maze and Push-T
seed: 0

# The experiment families, each the stages that make its results: `hwm run --family pusht` (or `make
# all FAMILY=pusht`) runs those and what they depend on.
families:
  maze: {description: "Diverse Maze (paper §4.3, appendix)", stages: [report]}
  pusht: {description: "Push-T (paper §4.2)", stages: [pusht_report]}
  franka: {description: "Franka arm in simulation (paper §4.1)", stages: [franka_report]}
  # `make analyses`: the maze's §5 analyses over the models `make all` trained, run only when named
  analyses: {description: "the paper's analyses on the maze and Push-T (§5, appendix)", optional: true,
             stages: [maze_analyses, pusht_analyses]}

stages:
  layouts:
    description: seeded 10x10 layouts (25 train / 20 test), acceptance rules of the paper
    entry: stages.maze.layouts:run
    outs: [layouts.json]

  datagen:
    description: random-action episodes on the training layouts, one job per shard (MCAP + npz)
    entry: stages.maze.datagen:run
    deps: [layouts]
    params: {split: train, n_shards: 250}  # paper: 200 episodes (580 MB of frames) per shard
    matrix: {shard: {range: 250}}
    outs: [episodes.mcap, episodes.npz]

  probegen:
    description: probe episodes on the test layouts (evaluation starts, prober training)
    entry: stages.maze.datagen:run
    deps: [layouts]
    params: {split: probe, episodes_per_layout: 50, n_shards: 2}
    matrix: {shard: [0, 1]}
    outs: [episodes.mcap, episodes.npz]

  stats:
    description: normalisation statistics of images, actions and velocities
    entry: stages.maze.stats:run
    deps: [datagen]
    outs: [stats.json]

  trials:
    description: test trials per distance band (hwm-maze-trials/1), starts from one half of each test layout's probe episodes
    entry: stages.maze.trials:run
    deps: [layouts, probegen]
    params: {split: test}
    outs: [trials.json]

  trials_val:
    description: validation trials from the other half of the probe episodes (the sweep's budgets are chosen on them)
    entry: stages.maze.trials:run
    deps: [layouts, probegen]
    params: {split: validation}
    outs: [trials.json]

  train_pldm:
    description: PLDM low-level world model (encoder + predictor) from pixels, with latent diagnostics
    entry: stages.maze.train_pldm:run
    deps: [datagen, stats, probegen]
    outs: [model.npz, metrics.npz, diagnostics.json]
    resources: {cpu: 1}

  train_hwm:
    description: HWM high-level predictor and macro-action encoder over the frozen low-level latent
    entry: stages.maze.train_hwm:run
    deps: [train_pldm, datagen, stats]
    outs: [model.npz, metrics.npz, diagnostics.json]

  sweep:
    description: closed-loop evaluation, one job per (method, band, planner budget)
    entry: stages.maze.sweep:run
    deps: [train_pldm, train_hwm, trials, trials_val, stats]
    matrix:
      - method: [flat]
        band: [[5, 8], [9, 12], [13, 16]]
        trials: [trials_val, trials]  # several budgets: the report chooses on validation, scores on test
        budget: [{samples: 125, horizon: 150}, {samples: 250, horizon: 200}, {samples: 250, horizon: 250}]
      - method: [hierarchical]
        band: [[5, 8], [9, 12], [13, 16]]
        trials: [trials_val, trials]
        budget: [{samples: 500, hl_samples: 2000, hl_horizon_max: 25}, {samples: 500, hl_samples: 2000, hl_horizon_max: 35},
                 {samples: 1000, hl_samples: 4000, hl_horizon_max: 47}]
      # CEM (the paper's Push-T / Franka planner) behind the same interface, flat, one budget
      - method: [flat]
        planner: [cem]
        band: [[5, 8], [9, 12], [13, 16]]
        budget: [{samples: 250, horizon: 200}]
    outs: [results.json, trajectories.npz]

  report:
    description: success tables with Clopper-Pearson intervals, Pareto plots, plan pictures, diagnostics
    entry: stages.maze.report:run
    deps: [sweep, train_pldm, train_hwm, layouts, trials, trials_val]  # the trials: the report says where they come from (make handwritten: the file)
    params: {profile: paper}
    outs: [report.md, report.html, summary.json, trials.csv]
    publish: reports  # hwm run / hwm report copy the finished (hash-verified) artifact here
    partial_inputs: true  # hwm report builds it from the sweep points stored so far and lists the missing ones

  # ---- the maze's analyses (`make analyses`): each varies one thing of the models above, planned on the
  # same test trials at one budget; the default rows are the main sweep's (hwm.maze.analyses)
  analysis_train_pldm:
    description: low levels with larger predictors (the model-size analysis; keypoint arch)
    entry: stages.maze.train_pldm:run
    deps: [datagen, stats, probegen]
    matrix: {pred_hidden: [256, 512]}
    outs: [model.npz, metrics.npz, diagnostics.json]
    resources: {cpu: 1}

  analysis_train_hwm:
    description: high levels of other strides, macro-action dimensions, or the chunk's primitive actions concatenated
    entry: stages.maze.train_hwm:run
    deps: [train_pldm, datagen, stats]
    # every block names all three axes: the analysis sweep's points pair with one high level each
    matrix:
      - {stride: [6, 8, 12, 14], macro_dim: [8], action_mode: [macro]}
      - {stride: [10], macro_dim: [2, 4, 16], action_mode: [macro]}
      - {stride: [10], macro_dim: [8], action_mode: [concat]}
    outs: [model.npz, metrics.npz, diagnostics.json]

  analysis_sweep_hl:
    description: closed-loop evaluation of the analyses' high levels on validation and test trials, one job per (variant, band, split)
    entry: stages.maze.sweep:run
    deps: [train_pldm, analysis_train_hwm, trials, trials_val, stats]
    matrix:  # the high level's horizon keeps stride x H_max = 350 env steps
      - {method: [hierarchical], highlevel: [analysis_train_hwm], stride: [6], macro_dim: [8], action_mode: [macro],
         trials: [trials_val, trials], band: [[9, 12], [13, 16]], budget: [{samples: 500, hl_samples: 2000, hl_horizon_max: 58}]}
      - {method: [hierarchical], highlevel: [analysis_train_hwm], stride: [8], macro_dim: [8], action_mode: [macro],
         trials: [trials_val, trials], band: [[9, 12], [13, 16]], budget: [{samples: 500, hl_samples: 2000, hl_horizon_max: 44}]}
      - {method: [hierarchical], highlevel: [analysis_train_hwm], stride: [12], macro_dim: [8], action_mode: [macro],
         trials: [trials_val, trials], band: [[9, 12], [13, 16]], budget: [{samples: 500, hl_samples: 2000, hl_horizon_max: 29}]}
      - {method: [hierarchical], highlevel: [analysis_train_hwm], stride: [14], macro_dim: [8], action_mode: [macro],
         trials: [trials_val, trials], band: [[9, 12], [13, 16]], budget: [{samples: 500, hl_samples: 2000, hl_horizon_max: 25}]}
      - {method: [hierarchical], highlevel: [analysis_train_hwm], stride: [10], macro_dim: [2, 4, 16], action_mode: [macro],
         band: [[9, 12], [13, 16]], budget: [{samples: 500, hl_samples: 2000, hl_horizon_max: 35}]}
      - {method: [hierarchical], highlevel: [analysis_train_hwm], stride: [10], macro_dim: [8], action_mode: [concat],
         trials: [trials_val, trials], band: [[9, 12], [13, 16]], budget: [{samples: 500, hl_samples: 2000, hl_horizon_max: 35}]}
    outs: [results.json, trajectories.npz]

  analysis_sweep_size:
    description: closed-loop evaluation of flat planners over the larger low levels on validation and test trials
    entry: stages.maze.sweep:run
    deps: [analysis_train_pldm, trials, trials_val, stats]
    matrix:
      - {method: [flat], lowlevel: [analysis_train_pldm], pred_hidden: [256, 512], trials: [trials_val, trials],
         band: [[9, 12], [13, 16]],
         budget: [{samples: 250, horizon: 200}]}
    outs: [results.json, trajectories.npz]

  maze_analyses:
    description: the analyses' tables and figures beside the paper's (stride, macro-actions, their dimension, model size, §5.2)
    entry: stages.maze.analyses:run
    deps: [sweep, analysis_sweep_hl, analysis_sweep_size, train_pldm, train_hwm, analysis_train_pldm, analysis_train_hwm]
    params: {profile: paper, hierarchical_budget: {samples: 500, hl_samples: 2000, hl_horizon_max: 35},
             flat_budget: {samples: 250, horizon: 200}}
    outs: [report.md, report.html, summary.json]
    publish: reports/analyses
    partial_inputs: true

  # ---- Push-T (§4.2): the simulator's ceiling and chance (pusht_sweep), the learned models (pusht_plan)
  pusht_datagen:
    description: scripted Push-T training episodes, one job per shard (MCAP + npz)
    entry: stages.pusht.datagen:run
    params: {n_episodes: 1000, n_shards: 10}
    matrix: {shard: {range: 10}}
    outs: [episodes.mcap, episodes.npz]

  pusht_valgen:
    description: held-out scripted Push-T episodes, one job per shard (MCAP + npz)
    entry: stages.pusht.datagen:run
    params: {n_episodes: 100, n_shards: 2}
    matrix: {shard: [0, 1]}
    outs: [episodes.mcap, episodes.npz]

  pusht_trials:
    description: test trials, start-goal pairs d = 25 / 50 / 75 steps apart on one half of the held-out episodes (hwm-pusht-trials/1)
    entry: stages.pusht.trials:run
    deps: [pusht_valgen]
    params: {split: test}
    outs: [trials.json]

  pusht_trials_val:
    description: validation trials from the other half of the held-out episodes (budgets, horizons, cost weights are chosen on them)
    entry: stages.pusht.trials:run
    deps: [pusht_valgen]
    params: {split: validation}
    outs: [trials.json]

  pusht_sweep:
    description: closed-loop Push-T evaluation with the simulator and chance, one job per (method, d, CEM budget)
    entry: stages.pusht.sweep:run
    deps: [pusht_trials]
    matrix:
      - method: [oracle, oracle_agent_only, random]
        d: [25, 50, 75]
        budget: [{samples: 300, iterations: 30, horizon: 5}]  # DINO-WM's CEM
    outs: [results.json]

  pusht_train_wm:
    description: Push-T low level from pixels (pose autoencoder, frozen; then the predictor), with diagnostics
    entry: stages.pusht.train_wm:run
    deps: [pusht_datagen, pusht_valgen]
    outs: [model.npz, metrics.npz, diagnostics.json]
    resources: {cpu: 2}

  pusht_train_hwm:
    description: Push-T HWM high level (macro-actions of dimension 4) over the frozen low-level latent
    entry: stages.pusht.train_hwm:run
    deps: [pusht_train_wm, pusht_datagen, pusht_valgen]
    outs: [model.npz, metrics.npz, diagnostics.json]
    resources: {cpu: 2}

  pusht_plan:
    description: closed-loop Push-T evaluation with the learned models, one job per (method, d, CEM budget, trial set)
    entry: stages.pusht.plan:run
    deps: [pusht_trials, pusht_trials_val, pusht_train_wm, pusht_train_hwm]
    matrix:
      - method: [flat]
        d: [25, 50, 75]
        trials: [pusht_trials_val, pusht_trials]  # a row with several configurations is chosen on validation
        budget: [{samples: 300, iterations: 30, horizon: 5}, {samples: 300, iterations: 30, horizon: 10}]
      - method: [hierarchical]
        d: [25, 50, 75]
        trials: [pusht_trials_val, pusht_trials]
        budget: [{hl_samples: 900, hl_iterations: 20, hl_horizon: 4, samples: 300, iterations: 30, horizon: 5},
                 {hl_samples: 900, hl_iterations: 20, hl_horizon: 5, samples: 300, iterations: 30, horizon: 5}]
    outs: [results.json]

  pusht_report:
    description: Push-T success table beside the paper's, Pareto plot at d = 50, plan pictures
    entry: stages.pusht.report:run
    deps: [pusht_sweep, pusht_plan, pusht_train_hwm]
    outs: [report.md, report.html, summary.json]
    publish: reports/pusht
    partial_inputs: true  # hwm report builds it from the points stored so far and lists the missing ones

  # `make analyses`, Push-T (§5): the macro-action dimension and model size, over the main tables' models
  pusht_analysis_train_wm:
    description: Push-T low levels of other predictor widths (model size vs hierarchy), the recipe otherwise
    entry: stages.pusht.train_wm:run
    deps: [pusht_datagen, pusht_valgen]
    matrix: {hidden: [512, 1024]}
    outs: [model.npz, metrics.npz, diagnostics.json]
    resources: {cpu: 2}

  pusht_analysis_train_hwm:
    description: Push-T high levels of other macro-action dimensions, and A_psi's code without its LayerNorm
    entry: stages.pusht.train_hwm:run
    deps: [pusht_train_wm, pusht_datagen, pusht_valgen]
    matrix: [{macro_dim: [2, 8], code_norm: [layernorm]}, {macro_dim: [4], code_norm: [none]}]
    outs: [model.npz, metrics.npz, diagnostics.json]
    resources: {cpu: 2}

  pusht_analysis_plan_hl:
    description: closed-loop Push-T evaluation of the analyses' high levels on validation and test trials
    entry: stages.pusht.plan:run
    deps: [pusht_trials, pusht_trials_val, pusht_train_wm, pusht_analysis_train_hwm]
    matrix:
      - {method: [hierarchical], highlevel: [pusht_analysis_train_hwm], macro_dim: [2, 8], code_norm: [layernorm],
         d: [50, 75], trials: [pusht_trials_val, pusht_trials],
         budget: [{hl_samples: 900, hl_iterations: 20, hl_horizon: 5, samples: 300, iterations: 30, horizon: 5}]}
      - {method: [hierarchical], highlevel: [pusht_analysis_train_hwm], macro_dim: [4], code_norm: [none],
         d: [50, 75], trials: [pusht_trials_val, pusht_trials],
         budget: [{hl_samples: 900, hl_iterations: 20, hl_horizon: 5, samples: 300, iterations: 30, horizon: 5}]}
    outs: [results.json]

  pusht_analysis_plan_size:
    description: closed-loop Push-T evaluation of flat planners over the larger low levels on validation and test trials
    entry: stages.pusht.plan:run
    deps: [pusht_trials, pusht_trials_val, pusht_analysis_train_wm]
    matrix:
      - {method: [flat], lowlevel: [pusht_analysis_train_wm], hidden: [512, 1024], d: [50, 75],
         trials: [pusht_trials_val, pusht_trials], budget: [{samples: 300, iterations: 30, horizon: 5}]}
    outs: [results.json]

  pusht_analyses:
    description: Push-T's analyses beside the paper's (macro-action dimension, model size, §5.2)
    entry: stages.pusht.analyses:run
    deps: [pusht_plan, pusht_sweep, pusht_analysis_plan_hl, pusht_analysis_plan_size, pusht_train_wm, pusht_train_hwm,
           pusht_analysis_train_wm, pusht_analysis_train_hwm]
    params: {profile: paper, hierarchical_budget: {hl_samples: 900, samples: 300}, flat_budget: {samples: 300, horizon: 5}}
    outs: [report.md, report.html, summary.json]
    publish: reports/analyses/pusht
    partial_inputs: true

  # ---- Franka (§4.1) in MuJoCo: scripted play, 17 task configurations, the simulator's rows and chance
  franka_datagen:
    description: scripted Franka play episodes (primitives with correlated noise), one job per shard (MCAP + npz)
    entry: stages.franka.datagen:run
    params: {n_episodes: 400, n_shards: 4}
    matrix: {shard: {range: 4}}
    outs: [episodes.mcap, episodes.npz]

  franka_valgen:
    description: held-out scripted Franka play (the world model's diagnostics), one shard
    entry: stages.franka.datagen:run
    params: {n_episodes: 40, n_shards: 1}
    matrix: {shard: [0]}
    outs: [episodes.mcap, episodes.npz]

  franka_trials:
    description: test trials, 10 pick-and-place and 7 drawer configurations with start noise, the expert's end state as goal (hwm-franka-trials/1)
    entry: stages.franka.trials:run
    params: {split: test}
    outs: [trials.json]

  franka_trials_val:
    description: validation trials from the other half of the seeds (choices are made on them)
    entry: stages.franka.trials:run
    params: {split: validation}
    outs: [trials.json]

  franka_sweep:
    description: closed-loop Franka evaluation with the simulator and chance, one job per (method, task family, CEM budget)
    entry: stages.franka.sweep:run
    deps: [franka_trials, franka_trials_val]
    matrix:
      - method: [random, oracle, oracle_subgoals]
        family: [pick_place, drawer]
        budget: [{samples: 32, iterations: 3, horizon: 2}]
    outs: [results.json]

  franka_train_wm:
    description: Franka low level from pixels and proprioception (keypoint autoencoder, frozen; then the predictor), with diagnostics
    entry: stages.franka.train_wm:run
    deps: [franka_datagen, franka_valgen]
    params: {ae_restarts: 3}  # the best cube read-out of 3 encoders after 400 steps: one training in five missed the cube
    outs: [model.npz, metrics.npz, diagnostics.json]
    resources: {cpu: 2}

  franka_train_hwm:
    description: Franka HWM high level (4-D macro-actions, N = 3 waypoints with a random middle one; or the delta-pose baseline) over the frozen low-level latent
    entry: stages.franka.train_hwm:run
    deps: [franka_train_wm, franka_datagen, franka_valgen]
    matrix: {action_mode: [macro, delta]}
    outs: [model.npz, metrics.npz, diagnostics.json]
    resources: {cpu: 2}

  franka_plan:
    description: closed-loop Franka evaluation with the learned models (flat; flat through the manual subgoals; hierarchical), one job per (method, family, budget, trial set)
    entry: stages.franka.plan:run
    deps: [franka_trials, franka_trials_val, franka_train_wm, franka_train_hwm]
    matrix:
      - method: [flat]
        family: [pick_place, drawer]
        trials: [franka_trials_val, franka_trials]
        budget: [{samples: 128, iterations: 5, horizon: 2}]
      - method: [subgoals]  # how long a manual subgoal may take before the next: chosen on validation
        family: [pick_place, drawer]
        trials: [franka_trials_val, franka_trials]
        subgoal_steps: [10, 25]
        budget: [{samples: 128, iterations: 5, horizon: 2}]
      - method: [hierarchical]
        family: [pick_place, drawer]
        trials: [franka_trials_val, franka_trials]
        action_mode: [macro, delta]  # HWM's learned macro-actions, the paper's delta-pose baseline
        budget: [{samples: 128, iterations: 5, horizon: 2}]
    outs: [results.json]

  franka_alignment:
    description: the paper's action-alignment table (first plans vs the expert's delta pose to the grasp point), learned macro-actions vs delta pose
    entry: stages.franka.alignment:run
    deps: [franka_trials, franka_train_wm, franka_train_hwm]
    outs: [alignment.json]

  franka_report:
    description: Franka success per task family and per configuration beside the paper's
    entry: stages.franka.report:run
    deps: [franka_sweep, franka_plan, franka_trials, franka_alignment, franka_train_wm]
    outs: [report.md, report.html, summary.json]
    publish: reports/franka
    partial_inputs: true

profiles:
  paper:
    description: the paper's scale (GPU or many workers)
    train_pldm: {params: {arch: paper, batch_size: 128, steps: 120000, predictor_steps: 0}, resources: {gpu: 1}}
    train_hwm: {params: {batch_size: 128, steps: 60000}, resources: {gpu: 1}}
  small:
    description: default make all, <= 60 min on a 2-core laptop
    layouts: {params: {n_train: 25, n_test: 20}}
    datagen:
      # 80 episodes per layout: with 40 the high level overfits (held-out error rises with longer training, measured)
      params: {episodes_per_layout: 80, n_shards: 4, resolution: 64, agent_radius: 0.4}
      matrix: {shard: [0, 1, 2, 3]}
    probegen:
      params: {episodes_per_layout: 10, resolution: 64, agent_radius: 0.4}
    # a short band beside the paper's three: the learned low level must plan near the start first
    trials: {params: {trials_per_band: 20, bands: [[1, 4], [5, 8], [9, 12], [13, 16]]}}
    trials_val: {params: {trials_per_band: 10, bands: [[1, 4], [5, 8], [9, 12], [13, 16]]}}
    # the keypoint low level (hwm.maze.keypoint): the paper's conv predictor does not learn to move the agent in
    # the minutes 2 cores give it (docs/experiments.md)
    train_pldm: {params: &small_pldm {arch: keypoint, steps: 1500, batch_size: 32, lr: 0.003}, resources: {cpu: 2}}
    train_hwm: {params: &small_hwm {steps: 3000, batch_size: 32, lr: 0.003}, resources: {cpu: 2}}
    sweep:
      # every method gets the paper's 500 env steps (hierarchical: 10 x 30 high-level steps + 200 flat ones);
      # the cost is summed over all predicted steps (the code sums the last 3 of 150+), the high level's is L1 on
      # its final prediction with sampling variance 1 (measured better than the code's MSE sum / variance 10)
      # the high level replans once per macro-step (10 env steps): the same success on D in [13,16] at a
      # quarter of the planning time (docs/experiments.md, 2026-12-16)
      params: &small_sweep {flat_steps: 500, flat_cost_last: 0, final_flat_steps: 200, low_horizon: 10,
                            hl_cost: l1_final, hl_noise_var: 1.0, hl_every: 10, max_rows: 8192, prober_frames: 200}
      matrix:
        - method: [random, oracle]  # the chance row and the ceiling at the learned flat planner's first budget
          band: [[1, 4], [5, 8], [9, 12], [13, 16]]
          budget: [{samples: 64, horizon: 32}]
        - method: [flat]
          band: [[1, 4], [5, 8], [9, 12], [13, 16]]
          trials: [trials_val, trials]  # two budgets: chosen on validation, scored on test
          budget: [{samples: 64, horizon: 32}, {samples: 128, horizon: 48}]
        - method: [hierarchical]
          band: [[1, 4], [5, 8], [9, 12], [13, 16]]
          trials: [trials_val, trials]
          budget: [{samples: 64, hl_samples: 256, hl_horizon_max: 30}, {samples: 64, hl_samples: 512, hl_horizon_max: 30}]
        - method: [bfs]
          band: [[1, 4], [5, 8], [9, 12], [13, 16]]
          budget: [{samples: 64, low_horizon: 16}]
        - method: [flat]
          planner: [cem]
          band: [[1, 4], [5, 8]]
          budget: [{samples: 128, horizon: 48}]
    # `make analyses`: the same recipes, one thing changed; hierarchical rows at the main sweep's 512-sample
    # budget with stride x H_max = 300 env steps, flat rows at its 128 x 48 budget
    analysis_train_pldm: {params: *small_pldm, resources: {cpu: 2}}
    analysis_train_hwm:  # the paper's extremes of the stride, Push-T's and Franka's macro-action dimension, concat
      params: *small_hwm
      resources: {cpu: 2}
      matrix:
        - {stride: [6, 14], macro_dim: [8], action_mode: [macro]}
        - {stride: [10], macro_dim: [4], action_mode: [macro]}
        - {stride: [10], macro_dim: [8], action_mode: [concat]}
    analysis_sweep_hl:
      params: *small_sweep
      matrix:
        - {method: [hierarchical], highlevel: [analysis_train_hwm], stride: [6], macro_dim: [8], action_mode: [macro],
           trials: [trials_val, trials], band: [[9, 12], [13, 16]], budget: [{samples: 64, hl_samples: 512, hl_horizon_max: 50}]}
        - {method: [hierarchical], highlevel: [analysis_train_hwm], stride: [14], macro_dim: [8], action_mode: [macro],
           trials: [trials_val, trials], band: [[9, 12], [13, 16]], budget: [{samples: 64, hl_samples: 512, hl_horizon_max: 21}]}
        - {method: [hierarchical], highlevel: [analysis_train_hwm], stride: [10], macro_dim: [4], action_mode: [macro],
           trials: [trials_val, trials], band: [[9, 12], [13, 16]], budget: [{samples: 64, hl_samples: 512, hl_horizon_max: 30}]}
        - {method: [hierarchical], highlevel: [analysis_train_hwm], stride: [10], macro_dim: [8], action_mode: [concat],
           trials: [trials_val, trials], band: [[9, 12], [13, 16]], budget: [{samples: 64, hl_samples: 512, hl_horizon_max: 30}]}
    analysis_sweep_size:
      params: *small_sweep
      matrix:
        - {method: [flat], lowlevel: [analysis_train_pldm], pred_hidden: [256, 512], trials: [trials_val, trials],
           band: [[9, 12], [13, 16]],
           budget: [{samples: 128, horizon: 48}]}
    maze_analyses: {params: {profile: small, hierarchical_budget: {samples: 64, hl_samples: 512, hl_horizon_max: 30},
                             flat_budget: {samples: 128, horizon: 48}}}
    report: {params: {profile: small}}
    pusht_valgen: {params: {n_episodes: 60, n_shards: 2}}  # halves: validation trials, test trials
    # 50 test trials per d (DINO-WM's count); the simulator rows plan the first 30 of them, so every row is paired
    pusht_trials: {params: {per_distance: 50}}
    pusht_trials_val: {params: {per_distance: 20}}
    pusht_sweep:
      params: {max_trials: 30}
      matrix:
        - method: [random]  # chance: a goal-blind cost, so CEM's plans are its random samples
          d: [25, 50, 75]
          budget: [{samples: 64, iterations: 1, horizon: 5}]
        - method: [oracle, oracle_agent_only]  # the ceiling, and the simulator walking the agent alone
          d: [25, 50, 75]
          budget: [{samples: 128, iterations: 5, horizon: 5}]
        - method: [oracle_subgoals]  # the ladder: the ceiling through the demonstration's states every 25 steps
          d: [50, 75]
          budget: [{samples: 128, iterations: 5, horizon: 5}]
    pusht_datagen: {params: {n_episodes: 4000, n_shards: 2}, matrix: {shard: [0, 1]}}  # 1000: flat 84 / 42 / 56%, demonstration subgoals -> learned 54% at d = 75 against the simulator's 77 (docs/experiments.md)
    pusht_train_wm: {params: {ae_steps: 1200, pred_steps: 3000}}
    pusht_train_hwm: {params: {steps: 4000}}  # 8000 gave +2 / 20 validation trials on one training, not on the next (docs/experiments.md); 4000 keeps the seeds profile in a session
    pusht_plan:
      # rows with several configurations plan them on the validation trials too: the report shows the test
      # point of the one that did best there (hwm.analysis.selection); the high-level horizon is the paper's per d
      matrix:
        - method: [flat]
          d: [25, 50, 75]
          trials: [pusht_trials_val, pusht_trials]
          budget: [{samples: 128, iterations: 10, horizon: 5}]
        - method: [flat]  # the paper's flat planner looks further at longer d (pred h 10 at d = 50, 15 at d = 75)
          d: [50]
          trials: [pusht_trials_val, pusht_trials]
          budget: [{samples: 128, iterations: 10, horizon: 10}]
        - method: [flat]
          d: [75]
          trials: [pusht_trials_val, pusht_trials]
          budget: [{samples: 128, iterations: 10, horizon: 15}]
        - method: [flat]  # the baseline: the agent's goal position alone (no block); one configuration, test only
          keypoint_cost: [agent_only]
          d: [25, 50, 75]
          budget: [{samples: 128, iterations: 10, horizon: 5}]
        - method: [hierarchical]
          d: [25]
          trials: [pusht_trials_val, pusht_trials]
          budget: [{hl_samples: 256, hl_iterations: 10, hl_horizon: 2, samples: 128, iterations: 10, horizon: 5},
                   {hl_samples: 512, hl_iterations: 10, hl_horizon: 2, samples: 300, iterations: 10, horizon: 5}]
        - method: [hierarchical]
          d: [50]
          trials: [pusht_trials_val, pusht_trials]
          budget: [{hl_samples: 256, hl_iterations: 10, hl_horizon: 4, samples: 128, iterations: 10, horizon: 5},
                   {hl_samples: 512, hl_iterations: 10, hl_horizon: 4, samples: 300, iterations: 10, horizon: 5}]
        - method: [hierarchical]
          d: [75]
          trials: [pusht_trials_val, pusht_trials]
          budget: [{hl_samples: 256, hl_iterations: 10, hl_horizon: 5, samples: 128, iterations: 10, horizon: 5},
                   {hl_samples: 512, hl_iterations: 10, hl_horizon: 5, samples: 300, iterations: 10, horizon: 5}]
        - method: [subgoals]  # the ladder: a perfect high level (the demonstration's states) over the learned low level
          d: [50, 75]
          budget: [{samples: 128, iterations: 10, horizon: 5}]
        - method: [flat, subgoals]  # the ablation: the low level's actions in the env's whole box, not its data's
          action_box: [env]
          d: [75]
          budget: [{samples: 128, iterations: 10, horizon: 5}]
        - method: [flat]
          action_box: [env]
          d: [25, 50]
          budget: [{samples: 128, iterations: 10, horizon: 5}]
    pusht_report: {params: {profile: small}}
    # `make analyses`: Push-T's variants at the main table's first budget per d (the high level's horizon the paper's)
    pusht_analysis_train_wm: {params: {ae_steps: 1200, pred_steps: 3000}, matrix: {hidden: [512]}}
    pusht_analysis_train_hwm: {params: {steps: 4000}}
    pusht_analysis_plan_hl:
      matrix:
        - {method: [hierarchical], highlevel: [pusht_analysis_train_hwm], macro_dim: [2, 8], code_norm: [layernorm], d: [50],
           trials: [pusht_trials_val, pusht_trials],
           budget: [{hl_samples: 256, hl_iterations: 10, hl_horizon: 4, samples: 128, iterations: 10, horizon: 5}]}
        - {method: [hierarchical], highlevel: [pusht_analysis_train_hwm], macro_dim: [2, 8], code_norm: [layernorm], d: [75],
           trials: [pusht_trials_val, pusht_trials],
           budget: [{hl_samples: 256, hl_iterations: 10, hl_horizon: 5, samples: 128, iterations: 10, horizon: 5}]}
        - {method: [hierarchical], highlevel: [pusht_analysis_train_hwm], macro_dim: [4], code_norm: [none], d: [50],
           trials: [pusht_trials_val, pusht_trials],
           budget: [{hl_samples: 256, hl_iterations: 10, hl_horizon: 4, samples: 128, iterations: 10, horizon: 5}]}
        - {method: [hierarchical], highlevel: [pusht_analysis_train_hwm], macro_dim: [4], code_norm: [none], d: [75],
           trials: [pusht_trials_val, pusht_trials],
           budget: [{hl_samples: 256, hl_iterations: 10, hl_horizon: 5, samples: 128, iterations: 10, horizon: 5}]}
    pusht_analysis_plan_size:
      matrix:
        - {method: [flat], lowlevel: [pusht_analysis_train_wm], hidden: [512], d: [50, 75],
           trials: [pusht_trials_val, pusht_trials], budget: [{samples: 128, iterations: 10, horizon: 5}]}
    pusht_analyses: {params: {profile: small, hierarchical_budget: {hl_samples: 256, samples: 128},
                              flat_budget: {samples: 128, horizon: 5}}}
    # Franka: two test trials per configuration (one validation); the simulator's rows plan the first of each,
    # so every row is paired on them (a simulated step with its IK costs ~6 ms: 192 of them per action)
    # Franka: two test trials per configuration (one validation); the simulator's rows plan the first of each
    # (a simulated step with its IK costs ~6 ms: 192 of them per action), the learned rows all of them (every
    # row is paired on the first)
    franka_trials: {params: {per_config: 2}}
    franka_trials_val: {params: {per_config: 1}}
    franka_sweep: {params: {max_trials: 1}}
    franka_report: {params: {profile: small}}
  seeds:
    # `make all PROFILE=seeds FAMILY=pusht`: small's Push-T rows on the first training seed, and the low and high
    # level trained from two more seeds, their d = 75 rows planned on each (the report's per-seed table)
    description: small, plus two more training seeds of Push-T's models planned at d = 75
    extends: small
    pusht_train_wm: {matrix: {replicate: [0, 1, 2]}}
    pusht_train_hwm: {matrix: {replicate: [0, 1, 2]}}
    pusht_plan:
      matrix:  # small's, each block on its seeds (a plan job takes the models of its own replicate)
        - {method: [flat], d: [25, 50], replicate: [0], trials: [pusht_trials_val, pusht_trials],
           budget: [{samples: 128, iterations: 10, horizon: 5}]}
        - {method: [flat], d: [50], replicate: [0], trials: [pusht_trials_val, pusht_trials],
           budget: [{samples: 128, iterations: 10, horizon: 10}]}
        - {method: [flat], d: [75], replicate: [0, 1, 2], trials: [pusht_trials_val, pusht_trials],
           budget: [{samples: 128, iterations: 10, horizon: 5}, {samples: 128, iterations: 10, horizon: 15}]}
        - {method: [flat], keypoint_cost: [agent_only], d: [25, 50, 75], replicate: [0],
           budget: [{samples: 128, iterations: 10, horizon: 5}]}
        - {method: [hierarchical], d: [25], replicate: [0], trials: [pusht_trials_val, pusht_trials],
           budget: [{hl_samples: 256, hl_iterations: 10, hl_horizon: 2, samples: 128, iterations: 10, horizon: 5},
                    {hl_samples: 512, hl_iterations: 10, hl_horizon: 2, samples: 300, iterations: 10, horizon: 5}]}
        - {method: [hierarchical], d: [50], replicate: [0], trials: [pusht_trials_val, pusht_trials],
           budget: [{hl_samples: 256, hl_iterations: 10, hl_horizon: 4, samples: 128, iterations: 10, horizon: 5},
                    {hl_samples: 512, hl_iterations: 10, hl_horizon: 4, samples: 300, iterations: 10, horizon: 5}]}
        - {method: [hierarchical], d: [75], replicate: [0, 1, 2], trials: [pusht_trials_val, pusht_trials],
           budget: [{hl_samples: 256, hl_iterations: 10, hl_horizon: 5, samples: 128, iterations: 10, horizon: 5},
                    {hl_samples: 512, hl_iterations: 10, hl_horizon: 5, samples: 300, iterations: 10, horizon: 5}]}
        - {method: [subgoals], d: [50, 75], replicate: [0], budget: [{samples: 128, iterations: 10, horizon: 5}]}
    pusht_report: {params: {profile: seeds}}
  quick:
    description: smoke run of every stage, < 5 min on 2 cores
    layouts: {params: {n_train: 3, n_test: 2}}
    datagen:
      params: {episodes_per_layout: 4, n_shards: 2, steps: 30, resolution: 64}
      matrix: {shard: [0, 1]}
    probegen:
      params: {episodes_per_layout: 4, steps: 30, resolution: 64}
    trials: {params: {trials_per_band: 4}}
    trials_val: {params: {trials_per_band: 2}}
    train_pldm: {params: &quick_pldm {steps: 30, batch_size: 8, window: 8, probe_episodes: 8, prober_steps: 30, pred_horizon: 8, predictor_steps: 10,
                          closed_loop_trials: 2, closed_loop_steps: 20}}
    train_hwm: {params: &quick_hwm {steps: 20, batch_size: 8, stride: 4, n_waypoints: 3, diag_starts: 8}}
    sweep:
      params: &quick_sweep {max_trials: 2, flat_steps: 20, final_flat_steps: 4, prober_frames: 50}
      matrix:
        - {method: [flat], band: [[5, 8]], trials: [trials_val, trials], budget: [{samples: 16, horizon: 8}, {samples: 16, horizon: 12}]}
        - {method: [hierarchical], band: [[5, 8]], trials: [trials_val, trials], budget: [{samples: 16, hl_samples: 16, hl_horizon_max: 3}]}
        - {method: [flat], planner: [cem], band: [[5, 8]], budget: [{samples: 16, horizon: 8}]}
        - {method: [random, oracle], band: [[5, 8]], budget: [{samples: 8, horizon: 8}]}
        - {method: [bfs], band: [[5, 8]], budget: [{samples: 8, low_horizon: 8}]}
    report: {params: {profile: quick}}
    # `make analyses PROFILE=quick`: one variant of each kind, a smoke run
    analysis_train_pldm: {params: *quick_pldm, matrix: {pred_hidden: [32]}}
    analysis_train_hwm:
      params: *quick_hwm
      matrix: [{stride: [3], macro_dim: [8], action_mode: [macro]}, {stride: [4], macro_dim: [8], action_mode: [concat]}]
    analysis_sweep_hl:
      params: *quick_sweep
      matrix:
        - {method: [hierarchical], highlevel: [analysis_train_hwm], stride: [3], macro_dim: [8], action_mode: [macro],
           trials: [trials_val, trials], band: [[5, 8]], budget: [{samples: 16, hl_samples: 16, hl_horizon_max: 3}]}
        - {method: [hierarchical], highlevel: [analysis_train_hwm], stride: [4], macro_dim: [8], action_mode: [concat],
           trials: [trials_val, trials], band: [[5, 8]], budget: [{samples: 16, hl_samples: 16, hl_horizon_max: 3}]}
    analysis_sweep_size:
      params: *quick_sweep
      matrix: [{method: [flat], lowlevel: [analysis_train_pldm], pred_hidden: [32], trials: [trials_val, trials],
                band: [[5, 8]], budget: [{samples: 16, horizon: 8}]}]
    maze_analyses: {params: {profile: quick, hierarchical_budget: {samples: 16, hl_samples: 16, hl_horizon_max: 3},
                             flat_budget: {samples: 16, horizon: 8}, bands: [[5, 8]]}}
    pusht_valgen: {params: {n_episodes: 2, n_shards: 2, steps: 60, resolution: 16}}
    pusht_trials: {params: {per_distance: 2, distances: [25, 50]}}
    pusht_trials_val: {params: {per_distance: 1, distances: [25, 50]}}
    pusht_sweep:
      matrix:
        - {method: [oracle, oracle_agent_only, random], d: [25, 50], budget: [{samples: 16, iterations: 2, horizon: 3}]}
        - {method: [oracle_subgoals], d: [50], budget: [{samples: 16, iterations: 2, horizon: 3}]}
    pusht_datagen: {params: {n_episodes: 4, n_shards: 2, steps: 60, resolution: 16}, matrix: {shard: [0, 1]}}
    pusht_train_wm: {params: {ae_steps: 20, ae_batch: 8, pred_steps: 20, pred_batch: 16, horizon: 2,
                              hidden: 32, depth: 1}}
    pusht_train_hwm: {params: {max_gap: 10, steps: 20, batch_size: 16, hidden: 32, depth: 1}}
    pusht_plan:
      matrix:
        - {method: [flat], d: [25], trials: [pusht_trials_val, pusht_trials],
           budget: [{samples: 16, iterations: 2, horizon: 3}, {samples: 16, iterations: 2, horizon: 5}]}
        - {method: [hierarchical], d: [25], trials: [pusht_trials_val, pusht_trials],
           budget: [{hl_samples: 16, hl_iterations: 2, hl_horizon: 2, samples: 16, iterations: 2, horizon: 3}]}
        - {method: [subgoals], d: [50], budget: [{samples: 16, iterations: 2, horizon: 3}]}
        - {method: [flat], keypoint_cost: [agent_only], d: [25], budget: [{samples: 16, iterations: 2, horizon: 3}]}
    pusht_report: {params: {profile: quick}}
    pusht_analysis_train_wm: {params: {ae_steps: 20, ae_batch: 8, pred_steps: 20, pred_batch: 16, horizon: 2, depth: 1},
                              matrix: {hidden: [64]}}
    pusht_analysis_train_hwm:
      params: {max_gap: 10, steps: 20, batch_size: 16, hidden: 32, depth: 1}
      matrix: [{macro_dim: [2], code_norm: [layernorm]}, {macro_dim: [4], code_norm: [none]}]
    pusht_analysis_plan_hl:
      matrix:
        - {method: [hierarchical], highlevel: [pusht_analysis_train_hwm], macro_dim: [2], code_norm: [layernorm], d: [25],
           trials: [pusht_trials_val, pusht_trials],
           budget: [{hl_samples: 16, hl_iterations: 2, hl_horizon: 2, samples: 16, iterations: 2, horizon: 3}]}
        - {method: [hierarchical], highlevel: [pusht_analysis_train_hwm], macro_dim: [4], code_norm: [none], d: [25],
           trials: [pusht_trials_val, pusht_trials],
           budget: [{hl_samples: 16, hl_iterations: 2, hl_horizon: 2, samples: 16, iterations: 2, horizon: 3}]}
    pusht_analysis_plan_size:
      matrix: [{method: [flat], lowlevel: [pusht_analysis_train_wm], hidden: [64], d: [25], trials: [pusht_trials_val, pusht_trials],
                budget: [{samples: 16, iterations: 2, horizon: 3}]}]
    pusht_analyses: {params: {profile: quick, hierarchical_budget: {hl_samples: 16, samples: 16},
                              flat_budget: {samples: 16, horizon: 3}, ds: [25]}}
    franka_datagen: {params: {n_episodes: 4, n_shards: 2, steps: 20}, matrix: {shard: [0, 1]}}
    franka_valgen: {params: {n_episodes: 2, steps: 20}}
    franka_train_wm: {params: {ae_steps: 20, ae_batch: 8, pred_steps: 20, pred_batch: 16, horizon: 2, hidden: 32, depth: 1}}
    franka_train_hwm: {params: {min_gap: 2, max_gap: 6, steps: 20, batch_size: 16, hidden: 32, depth: 1}}
    franka_plan:
      params: {max_steps: 12}
      matrix: [{method: [flat, subgoals], family: [pick_place], trials: [franka_trials_val, franka_trials],
                budget: [{samples: 8, iterations: 1, horizon: 2}]},
               {method: [hierarchical], action_mode: [macro, delta], family: [pick_place], trials: [franka_trials],
                budget: [{samples: 8, iterations: 1, horizon: 2}]}]
    franka_trials: {params: {per_config: 1, tasks: [pick_place_0, drawer_0]}}
    franka_trials_val: {params: {per_config: 1, tasks: [pick_place_0, drawer_0]}}
    franka_sweep:
      params: {max_steps: 12}
      matrix: [{method: [random, oracle, oracle_subgoals], family: [pick_place, drawer],
                budget: [{samples: 8, iterations: 1, horizon: 2}]}]
    franka_alignment: {params: {samples: 8, iterations: 1, hl_samples: 8, hl_iterations: 1, seeds: 1}}
    franka_report: {params: {profile: quick}}
