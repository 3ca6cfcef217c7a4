"""What turns observations into actions and back, written once for training, evaluation, export and rollouts:
the normalisation transforms (`transforms`), the instruction/T-CoT text encoding (`text`) and the 2 Hz plan
(`plan.plan_chunk`)."""
