"""rtvla-edge: take a distilled RT-VLA driving model from a PyTorch checkpoint to a car.

The house plan: packages in layers, top to bottom; each imports only packages on the layers below
it, and siblings on one layer do not import each other (`lint-imports`, the contracts in
pyproject.toml; a test fails on any import cycle, imports inside functions included).

    cli/          commands only: common.py (shared options, emit, progress), one module per
                  command family, main.py registering them all                  -> everything below
    demo/         the main job: both models side by side, its cost said up front -> profiling, quantize, exporters, ...
    fleet/        many logs or samples, in-process or on Ray: explain, teacher targets -> distill, offline, ...
    vocab/        building a commentary vocabulary from text or distillation data -> distill, runtime, core
    distill/      training a student: the paper's losses, data folders, stored teacher targets -> models, runtime, core
    profiling/    the profiler: latency per mode, the machine's limits, reports     -> models, runtime, core
    quantize/     the precision ladder: fp16, int8, int4 passes, auto            -> exporters, validate, interchange, ...
    exporters/    torch -> ONNX per graph family, the export pipeline, publishing a bundle -> validate, models, publish, ...
    validate/     the comparator, parity runs, task-level gates, `validate`      -> models, runtime, core
    interchange/  `import`: GGUF, Hugging Face, timm, InternVL2, SimLingo -> checkpoint -> models, core
    models/       the torch reference models, key maps, the checkpoint contract, parameters and GFLOPs -> core
    publish/      guarded, staged, atomic replacement of output directories      -> core
    signing/      Ed25519 key pairs and signing a bundle (verification is the runtime's) -> runtime, core
    offline/      host tools over the runtime, torch-free: drive a video, explain a recorder log -> runtime, core
    runtime/      the embedded runtime, what a vehicle image carries: onnxruntime, numpy, opencv;
                  bundles, runners, controller, CARLA agent, recorder, a bundle's vocabulary, targets -> core
    core/         errors, config, profiles and their gate schema, tokens, scenes, paths, the one reader for
                  untrusted files and its schema; numpy/opencv/stdlib only
    profiles/     model and target profiles (TOML), package data, no code
"""

__version__ = "0.1.0"
