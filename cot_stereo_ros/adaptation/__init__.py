"""Adapting the network to the user's cameras without ground truth.

- :mod:`.offline`: the ``train_from_bag`` workflow (pairs -> check -> train -> check, the safety rule);
- :mod:`.report`: its report (figures, markdown, JSON);
- :mod:`.check`: the held-out check (is a network better or worse on pairs it was not trained
  on? photometric error, left-right failures, D1 against SGBM's confident matches), used by the
  offline workflow before it writes adapted weights and by the online learner before each
  hand-over;
- :mod:`.recipe`: where the offline and online settings come from (config/);
- :mod:`.reservoir`: the online learner's pair memory (recent and older pairs, a held-out part);
- :mod:`.online`: the background learner inside ``disparity_node`` (``adapt.*`` parameters).
"""
