"""``dvlo4d study``: the paper's ablation rows (:mod:`dvlo4d.study.rows`) trained x seeds with a
fixed budget (:mod:`dvlo4d.study.runner`), kept run by run (:mod:`dvlo4d.study.results`), reported
with paired statistics (:mod:`dvlo4d.study.report`, :mod:`dvlo4d.study.stats`) and sent to SLURM
as an array job (:mod:`dvlo4d.study.slurm`)."""
