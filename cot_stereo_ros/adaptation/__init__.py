"""Adapting the network to the user's cameras without ground truth.

- :mod:`.check`: the held-out photometric check (is a network better or worse on pairs it was
  not trained on?), used by ``train_from_bag`` before it writes adapted weights and by the online
  learner before each hand-over;
- :mod:`.reservoir`: the online learner's pair memory (recent and older pairs, a held-out part);
- :mod:`.online`: the background learner inside ``disparity_node`` (``adapt.*`` parameters).

The offline workflow (bag -> pairs -> trainer -> report) is ``cot_stereo_ros.train_from_bag``.
"""
