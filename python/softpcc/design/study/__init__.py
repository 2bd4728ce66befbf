"""Parameter studies: grids and seeded Monte Carlo of full co-simulations, on Dask.

The rooms, in the order they build on each other:

* :mod:`.store` -- ``runs.jsonl``, appended a run at a time, and its scan (resume);
* :mod:`.stats` -- percentiles, sensitivities and figures from a :class:`StudyTable`;
* :mod:`.execution` -- runs here or on any Dask cluster, shipping the scenario and
  FMUs to the workers (:func:`run_one`, :func:`connect`);
* :mod:`.check` -- every run's overrides checked before any starts;
* :mod:`.run` -- study files (:func:`load_study`, :func:`study_from_options`) and
  :func:`run_study`, the study's entry point (its docstring documents the file format).
"""

from softpcc.design.study.store import RunStore
from softpcc.design.study.stats import StudyTable, format_table, study_statistics
from softpcc.design.study.execution import connect, disconnect, run_one
from softpcc.design.study.check import key_sources, validate_study
from softpcc.design.study.run import (
    METRICS, Runs, Study, StudyResult, load_study, local_fmus, run_key, run_study,
    study_from_dict, study_from_options, study_tasks)

__all__ = [
    "RunStore", "StudyTable", "format_table", "study_statistics", "connect", "disconnect",
    "run_one", "key_sources", "validate_study", "METRICS", "Runs", "Study", "StudyResult",
    "load_study", "local_fmus", "run_key", "run_study", "study_from_dict",
    "study_from_options", "study_tasks"]
