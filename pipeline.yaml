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
    matrix: {shard: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29, 30, 31, 32, 33, 34, 35, 36, 37, 38, 39, 40, 41, 42, 43, 44, 45, 46, 47, 48, 49, 50, 51, 52, 53, 54, 55, 56, 57, 58, 59, 60, 61, 62, 63, 64, 65, 66, 67, 68, 69, 70, 71, 72, 73, 74, 75, 76, 77, 78, 79, 80, 81, 82, 83, 84, 85, 86, 87, 88, 89, 90, 91, 92, 93, 94, 95, 96, 97, 98, 99]}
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
