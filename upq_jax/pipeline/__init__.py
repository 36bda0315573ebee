"""The product's pipeline: data -> pretrain -> finetune -> report into one results folder.

`folder` guards the results folder, `datasets` resolves a task's data, `stages` runs the
pretraining and fine-tuning stages, `placement` decides where evaluations run, `report` writes
the table and curves (`plots`)."""

from upq_jax.pipeline.datasets import check_data, format_datasets, resolve, stage_data
from upq_jax.pipeline.folder import ResultsFolderError, default_out, format_devices, prepare_out, record_config
from upq_jax.pipeline.placement import TRAIN_EVAL_MIN_RUNS, eval_site
from upq_jax.pipeline.report import format_table, overrides, preset_label, report, summarize
from upq_jax.pipeline.settings import Stages
from upq_jax.pipeline.stages import run_all, run_grid, stage_finetune, stage_pretrain, stage_report

__all__ = [
    "TRAIN_EVAL_MIN_RUNS",
    "ResultsFolderError",
    "Stages",
    "check_data",
    "default_out",
    "eval_site",
    "format_datasets",
    "format_devices",
    "format_table",
    "overrides",
    "prepare_out",
    "preset_label",
    "record_config",
    "report",
    "resolve",
    "run_all",
    "run_grid",
    "stage_data",
    "stage_finetune",
    "stage_pretrain",
    "stage_report",
    "summarize",
]
