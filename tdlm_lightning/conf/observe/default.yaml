points_per_decade: 10   # log-spaced measurement grid of E, A (and of the correlations after each t_w)
t_w_auto: []            # extra waiting times (MD time) with their own snapshot for c_l, C_l
overlap_times: null     # times after the spawn whose full overlap matrices go to overlaps.npz (null: t*)
test_overlaps: true     # overlaps of the sign test network's internal representations (Fig. 3d)
