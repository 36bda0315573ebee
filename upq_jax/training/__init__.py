"""Loops: an epoch is one jitted `lax.scan`, a sweep is a `vmap` over runs. Offline pretraining
(`pretrain`), online fine-tuning (`finetune`), evaluation rollouts (`evaluate`), the host-side
epoch loop with checkpoints and progress (`runner`) and multi-device placement (`sharding`)."""
