#!/usr/bin/env bash
# The reference check's TensorFlow venv, .venv-tf beside the project's .venv (never imported by the package):
# the versions the authors' MWM code runs with on a current Python (3.11) and CPU.
#
#   bash benchmarks/reference_check/setup_tf.sh            # then: python benchmarks/reference_check/run.py ...
#   TF_VENV=/elsewhere bash benchmarks/reference_check/setup_tf.sh
#
# tensorflow-cpu 2.15.1 (Keras 2.15, whose legacy Adam is TensorFlow 2.6's), tensorflow-probability 0.23.0,
# ruamel.yaml < 0.18 (the authors' code calls yaml.safe_load) and numpy 1.26. tfimm 0.2.14 (their ViT blocks)
# declares Python < 3.11 and runs on 3.11: it is installed without that check and without its dependencies,
# which pull another TensorFlow.
set -euo pipefail
cd "$(dirname "$0")/../.."
venv="${TF_VENV:-.venv-tf}"
python3 -m venv "$venv"
"$venv/bin/python" -m pip install -q --upgrade pip
"$venv/bin/pip" install -q tensorflow-cpu==2.15.1 tensorflow-probability==0.23.0 ruamel.yaml==0.17.21 numpy==1.26.4
"$venv/bin/pip" install -q --no-deps --ignore-requires-python tfimm==0.2.14
TF_CPP_MIN_LOG_LEVEL=3 "$venv/bin/python" -c "import tensorflow as tf, tfimm; print(f'setup_tf.sh: TensorFlow {tf.__version__}, tfimm {tfimm.__version__} in $venv')"
