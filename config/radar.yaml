# Planar automotive radar (the simulator's default world, Oxford Radar RobotCar): the paper's radar
# setting. Options not named here take the defaults in direg_core/config.py.
voxel:
  dim: 2
  voxel_size: 0.5
  feature_fields: [rcs]
  feature_offset: [0.0]
  feature_scale: [10.0]
# RANSAC sees the 12 nearest target features of each source voxel, not only the nearest (on
# radar a voxel's nearest feature is its true partner for ~6 % of voxels), and refits the pose at
# tau_1 and then at tau_1 / 2 (the 2-voxel band admits the partner's neighbours, which drag a
# refit). IR and FMR still use the nearest neighbour. k picked without GT, by forward-backward
# agreement (0.5 m / 1 deg) on 200 val pairs of the 30-min direg model: k = 1 53.5 %, 5 78.0 %,
# 8 78.5 %, 12 79.5 %, 20 71.5 %, 32 73.5 %. The same model on the 200 test pairs: RR 51.0 % as
# trained (k = 1, tau_1 refit), 57.0 % with the tau_1 / 2 refit, 75.5 % with k = 12 as well
# (74.0 % with the preemptive scoring RANSAC uses above 512 candidates). The teacher keeps k = 1
# and the tau_1 refit (train.teacher_top_k / teacher_refine_thresholds, the defaults): a 30-min
# direg run with the teacher on the 12 nearest as well scored 67.5 % on the same protocol, one
# with the nearest-neighbour teacher refitting at tau_1 / 2 too 70.5 %. Re-checked on the rival
# weight 2 model (runs/s14_rw2): agreement k = 6 86.0 %, 8 87.0 %, 12 88.0 %, 16 84.5 % (test RR
# 83.0 / 83.5 / 88.0 / 86.0 %): k stays 12.
matching:
  top_k: 12
ransac:
  iterations: 5000
  inlier_threshold_voxels: 2.0
  refine_thresholds: [1.0, 0.5]
  # The GNSS prior as a soft position prior in RANSAC's score (teacher and inference): the
  # simulator's consumer GNSS errs by 1.5 m bias + 2.5 m walk per axis and car, so the relative
  # prior of two cars by sqrt(2 * (1.5^2 + 2.5^2)) = 4.1 m per axis. Set it from the receiver's
  # reported covariance on real drives; 0 scores inliers alone (the paper).
  prior_sigma_m: 4.0
icp:
  enabled: false
train:
  mode: direg
  batch_size: 8
  # FCGF's 0.1 is for 3DMatch. Radar batches hold ~1,500 voxels; 10 min of direg each (1.3-1.7k
  # steps), picked by the unsupervised val FMR (no GT): lr 0.03 4.2 %, 0.1 16.7 %, 0.3 25.0 %,
  # 0.6 25.0 %, 1.0 22.9 %; of the tied two the one nearer FCGF's value.
  lr: 0.3
  # The teacher also registers each pair target -> source and a pair whose two poses disagree by
  # more than 1 m / 2 deg gets no positives; it labels up to 3 batches of candidates per step to
  # fill one (FINDINGS pitfall 3; the paper uses every label). On 200 training pairs a 30-min
  # teacher without it labelled 48 % of pairs wrong; of the labels this gate keeps (52 %), 21 %
  # (bench/bench_label_quality.py; positives right 44 -> 66 %).
  # 30 min of direg (bench_core_table, 200 test pairs): RR 36.5 % without, 45.0 and 47.5 % in two
  # runs with it; picked, as 2 m / 3 deg with a pool of 2, by the unsupervised val FMR (73 vs 44 %).
  label_max_cycle_m: 1.0
  label_max_cycle_deg: 2.0
  label_pool: 3
  # Rival negatives (the paper has none): the pairs that the teacher RANSAC's best rival pose
  # would make positives (a slide along periodic posts pairs each post with its neighbour) are
  # negatives of the loss. Trained teacher, 120 training pairs: 202 per labelled pair, 12.8 % of
  # them positives under GT (against 32.9 % of the positives wrong). 30 min of direg with it
  # (bench_core_table, 200 test pairs): RR 83.5 % (rotated 80.0 %, FMR 74.5 %, 5,439 steps)
  # against 70.0 / 74.0 % without, supervised 80.0 %; a second run, 25 min: 82.5 % (4,653 steps).
  # Three rivals (ransac.num_rivals: 3, their pairs pooled): 82.0 % (last.pt 84.5 %): no gain.
  rival_negatives: true
  # The rival term weighs 2 against the FCGF terms' 1: 30 min of direg (same bench, 200 test
  # pairs): weight 1 83.5 / 82.5 % (two runs), 2 88.0 % (last.pt 87.0 %, 5,250 steps), 3 82.5 %;
  # on 500 other test pairs (chosen on none; bench/bench_held_out.py): weight 1 83.4 %, 2 88.8 %,
  # 3 83.2 %, supervised 80.4 %. A second seed of weight 2: 86.5 % (6,043 steps). Chosen without
  # GT as well: the forward-backward agreement on 200 val pairs (bench/bench_selection.py) ranks
  # ten runs (30 min, one 25) nearly as their test RR does (Spearman +0.93, weight 2 first), the
  # val FMR does not (-0.44). Held-out 500 pairs: the two weight-2 runs 88.8 / 88.6 %.
  rival_weight: 2.0
  # train.label_max_ambiguity (off here): slides along periodic posts pass the gate above (they
  # agree both ways). Adding "ambiguity < 0.8" (bench_label_quality, trained teacher): kept 60.5
  # -> 42.5 %, wrong 17.4 -> 11.8 %, positive precision 69.9 -> 74.2 %; yet 30 min of direg with
  # it (and label_pool 4 to fill the batches) scored RR 72.0 % (4,767 steps) against 70.0 / 74.0 %
  # without: the student learns no better from cleaner, fewer, easier pairs.
  # Label step t + 1 on the second core while the student trains on step t (the labelling teacher
  # is one EMA update older), in a process of its own (train.overlap_worker, default "process"):
  # 30 min, 1 torch thread, gate as above: 2,005 / 2,670 steps sequential (another run on the
  # other core), 3,345 with a labelling thread (GIL-bound), 4,459 with the process; RR 47.5 / 45.0
  # -> 49.0 -> 51.0 %, FMR 49.0 / 57.5 -> 58.0 -> 73.0 %, RR rotated 35.5 / 38.0 -> 40.0 -> 46.5 %.
  overlap_teacher: true
  momentum: 0.8
  weight_decay: 1.0e-4
  # 0.95 (lr 0.3 -> 0.07 over 30 min, rival weight 2): RR 82.0 % against 88.0 / 86.5 %.
  lr_decay: 0.99
eval:
  rte_threshold: 0.5
  rre_threshold_deg: 1.0
  fmr_inlier_distance: 1.0
  fmr_inlier_ratio: 0.05
