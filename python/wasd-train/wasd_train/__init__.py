"""wasd-train: training and ONNX export toolchain for the wasd project.

`wasd_train.export_fixtures` builds the tiny, seeded fixture models in `fixtures/tiny/` that the
Rust side tests its ONNX loader, prefill, tree verification, World-Aware Bias and drafter against.
The ONNX contract is written down in `docs/MODEL_CONTRACT.md`.
"""

__version__ = "0.1.0"
