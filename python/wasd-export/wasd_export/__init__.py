"""Export Hugging Face OpenVLA checkpoints into the wasd model contract (``wasd-model/1``).

``wasd-export openvla CHECKPOINT_DIR OUT_DIR`` reads the published layout (``config.json``,
sharded ``*.safetensors`` + ``model.safetensors.index.json``, ``preprocessor_config.json``, the
tokenizer files) and writes a target directory that ``wasd inspect`` accepts.
``wasd-distill-drafter TARGET_DIR DATA OUT_DIR`` (``wasd_export.distill``) distils an EAGLE drafter
for any contract target from its ONNX graphs, on frames and instructions (``wasd_export.frames``).
``wasd_export.tiny_checkpoint`` writes a small seeded checkpoint of the same layout for tests."""
