"""Batch mode: many scans to a folder of VR assets (``python -m scan_to_cad batch``, docs/batch.md).

Not shipped in the Blender extension (blender_manifest.toml excludes /batch/): it needs tqdm and,
for the Ray engine, ray. The parent process never loads Blender; each worker (a local process or
a Ray actor, worker.Worker) loads bpy, open3d and the models once and runs
operators.files_job.reconstruct_to_files per scan.

  inputs.py   INPUT arguments -> the scans (files, folders by the readers' extensions, globs), names, hashes
  index.py    the index rows, index.json / index.csv / index.html (written together), --resume's test
  worker.py   the worker: one scan -> one index row (failures become failed rows)
  engines.py  the local engine (worker processes) and the Ray engine (actors), one interface
  run.py      the batch: plan, schedule (a dead worker's scan retried once), index after each scan, signals
  shards.py   generate and rooms on the same engines: their shards / rooms on workers or Ray actors
"""
