# travpro on JetPack 6 (L4T r36: Ubuntu 22.04, glibc 2.35), from the aarch64 builds of
# .ci/jetpack.sh (glibc ≤ 2.35, checked with readelf) and the aarch64 wheel. Documented, not built
# in CI (no aarch64 Docker here). Staging and build, on any machine with Docker + binfmt/qemu or on
# the Jetson:
#
#   mkdir -p /tmp/jetson && cp target/aarch64-unknown-linux-gnu/release/travpro \
#     target/aarch64-unknown-linux-gnu/release/libtravpro.so include/travpro.h \
#     target/wheels/travpro-*-manylinux_2_35_aarch64.whl /tmp/jetson/
#   docker build -f docker/jetson/Dockerfile -t travpro:r36 /tmp/jetson
#   docker run --rm --runtime nvidia travpro:r36          # prints `travpro info`
#
# --runtime nvidia mounts L4T's GPU driver, including the Vulkan ICD wgpu uses.
FROM nvcr.io/nvidia/l4t-base:r36.2.0

RUN apt-get update \
 && apt-get install -y --no-install-recommends libvulkan1 python3 python3-pip python3-numpy \
 && rm -rf /var/lib/apt/lists/*

COPY travpro /usr/local/bin/travpro
COPY libtravpro.so /usr/local/lib/libtravpro.so
COPY travpro.h /usr/local/include/travpro.h
COPY travpro-*-manylinux_2_35_aarch64.whl /tmp/
RUN ldconfig \
 && python3 -m pip install --no-cache-dir --no-deps /tmp/travpro-*.whl \
 && rm /tmp/travpro-*.whl \
 && python3 -c "import travpro; print(travpro.__file__)"

ENV WGPU_BACKEND=vulkan
CMD ["travpro", "info"]
