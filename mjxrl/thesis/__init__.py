"""Thesis tooling: ``mjxrl reproduce`` runs the thesis' comparisons and reports ours against its numbers.

Nothing of the trainer imports this package; it only drives ``mjxrl`` command lines.

* ``catalogue``: the thesis' numbers (``configs/reproduction/thesis.toml``) and the comparisons
  (``configs/reproduction/comparisons.toml``) as data: ``COMPARISONS``, ``Claim``;
* ``runner``: planning a comparison's jobs (``plan``, ``Options``, ``Job``), the reproduction
  directory's ``plan.json`` / ``ledger.json`` and the subprocess runner with its time budget and
  resume (``run``);
* ``report``: the verdict rule (``verdict``), per-seed statistics, tables and figures per
  comparison, the Markdown report (``report``);
* ``cli``: ``mjxrl reproduce``'s parser and handler (``add_parser``, ``handle``).
"""
