"""The pipeline above training, evaluation and export: a run directory (`run`), the state its stages share
(`context`), and the stages themselves: synthesis (`synthesis`, with the env/expert setup it shares with the
synth CLI in `task_setup` and its durable per-task records in `records`), VMAE / stage 1 / stage 2 training
(`train_stages`), closed-loop evaluation (`evaluate`) and export (`export`). Only the CLIs and experiment
scripts import it."""
