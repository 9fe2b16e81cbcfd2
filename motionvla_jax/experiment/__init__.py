"""End-to-end experiments: the paper's with-vs-without-motion comparison at CPU scale in a real simulator.

``metaworld`` runs data generation -> stage 1 / stage 2 training of each arm -> closed-loop evaluation -> report;
``report`` turns the per-arm results into the paper's table, ``results.json`` and plots.
"""
