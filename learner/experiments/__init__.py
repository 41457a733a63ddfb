"""Experiment drivers, apart from the library: d4pg (`python -m learner.experiments.d4pg`: offline runs,
evaluation curves, the Table II ablations), online (`flywheel online run|report`: Table 5.1), and the
shell scripts that chain the services (build_store.sh, iterate.sh: the paper's loop). They may import
anything, plotting included; nothing in the library imports them.
"""
