"""The perception task shared by edge and cloud: a TaxiNet-style runway generator and the two ResNet-18s.

* :mod:`perception.runway`: the camera model and the renderer (NumPy, deterministic, vectorized);
* :mod:`perception.dataset`: disjoint train/calibration/test splits and TaxiNet-format folders;
* :mod:`perception.preprocess`: the one preprocessing definition (decode, resize, standardize);
* :mod:`perception.models`: the fp32 ResNet-18 and its int8 twin (static PTQ, x86 engine);
* :mod:`perception.engines`: which of torch's quantized engines an int8 model runs with;
* :mod:`perception.predictor`: serving a model in timed preprocess / infer / postprocess stages;
* :mod:`perception.train`, :mod:`perception.cli`: training, evaluation, benchmarks, calibration.

Only :mod:`perception.runway` and :mod:`perception.dataset` work without torch.
"""
