interval: 10          # histograms of costs and ζ every this many iterations (scalars: every one)
figure_every: 100     # trajectory and cost figures every K iterations and at the end; 0: only at the end;
                      # null: no figures (scalars and histograms only; a study or a sweep that draws its own)
checkpoint_every: 25  # checkpoints/last.pt every K iterations; 0: only final.pt at the end
n_trajectories: 100   # training paths drawn in the trajectory figure
progress: true        # tqdm progress bar
# torch CPU threads. 1 is fastest here: the per-step tensors are small, and extra threads
# only contend (measured 20x slower with 2 threads on a busy 2-core machine). null: torch's default.
num_threads: 1
