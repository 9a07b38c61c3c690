#!/usr/bin/env bash
# Run a command with the kernels an AVX2-only CPU (such as an AMD EPYC) runs, on an AVX-512 machine:
#   bash scripts/avx2.sh bash scripts/test.sh      # the suite as such a CPU computes it
# torch's own kernels, oneDNN, OpenCV's dispatched code and its IPP, numpy's SIMD loops, and the OpenBLAS
# inside numpy and pycolmap (COLMAP's bundle adjustment). ONNX Runtime's kernels have no such switch.
set -euo pipefail
export ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2 OPENCV_IPP=avx2
export NPY_DISABLE_CPU_FEATURES=X86_V4 OPENBLAS_CORETYPE=Haswell
# OpenCV warns of every feature named that this CPU lacks: name only those it has
flags=$(grep -m1 '^flags' /proc/cpuinfo)
opencv=()
[[ $flags == *avx512f* ]] && opencv+=(AVX512-COMMON AVX512-SKX)
[[ $flags == *avx512_vnni* ]] && opencv+=(AVX512-CLX)
[[ $flags == *avx512ifma* ]] && opencv+=(AVX512-CNL)
[[ $flags == *avx512_vbmi2* ]] && opencv+=(AVX512-ICL)
OPENCV_CPU_DISABLE=$(IFS=,; echo "${opencv[*]}")
export OPENCV_CPU_DISABLE
exec "$@"
