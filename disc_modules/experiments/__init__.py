"""The experiment side: what makes and reads this repository's results.

Demo data (:mod:`~disc_modules.experiments.data`), environments
(:mod:`~disc_modules.experiments.envs`), training (:mod:`~disc_modules.experiments.train`),
evaluation, few-shot adaptation, statistics, reports, provenance, results records, the
command-line helpers and the analyses. It imports the core (the rest of
``disc_modules``); the core never imports it (:mod:`disc_modules.layout`,
``tests/test_layout.py``).
"""
