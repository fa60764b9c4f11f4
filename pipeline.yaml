# hwm pipeline: Diverse Maze (paper §4.3 and appendix). Stage params default to the paper's
# values in each stage module's Params; profiles scale them down for CPUs.
version: 1
description: Hierarchical Planning with Latent World Models -- Diverse Maze
seed: 0

stages:
  layouts:
    description: seeded 10x10 layouts (25 train / 20 test), acceptance rules of the paper
    entry: stages.layouts:run
    outs: [layouts.json]

  datagen:
    description: random-action episodes on the training layouts, one job per shard (MCAP + npz)
    entry: stages.datagen:run
    deps: [layouts]
    params: {split: train, n_shards: 100}
    matrix: {shard: {range: 100}}
    outs: [episodes.mcap, episodes.npz]

  probegen:
    description: probe episodes on the test layouts (evaluation starts, prober training)
    entry: stages.datagen:run
    deps: [layouts]
    params: {split: probe, episodes_per_layout: 50, n_shards: 2}
    matrix: {shard: [0, 1]}
    outs: [episodes.mcap, episodes.npz]

  stats:
    description: normalisation statistics of images, actions and velocities
    entry: stages.stats:run
    deps: [datagen]
    outs: [stats.json]

  trials:
    description: evaluation trials per distance band (hwm-maze-trials/1)
    entry: stages.trials:run
    deps: [layouts, probegen]
    outs: [trials.json]

profiles:
  paper:
    description: the paper's scale (GPU or many workers)
  small:
    description: default make all, <= 60 min on a 2-core laptop
    layouts: {params: {n_train: 25, n_test: 20}}
    datagen:
      params: {episodes_per_layout: 40, n_shards: 4, resolution: 64}
      matrix: {shard: [0, 1, 2, 3]}
    probegen:
      params: {episodes_per_layout: 10, resolution: 64}
    trials: {params: {trials_per_band: 20}}
  quick:
    description: smoke run of every stage, < 5 min on 2 cores
    layouts: {params: {n_train: 3, n_test: 2}}
    datagen:
      params: {episodes_per_layout: 4, n_shards: 2, steps: 30, resolution: 32}
      matrix: {shard: [0, 1]}
    probegen:
      params: {episodes_per_layout: 4, steps: 30, resolution: 32}
    trials: {params: {trials_per_band: 4}}
