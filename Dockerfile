# pmrac-mav: companion-computer P-MRAC flight controller + bundled PX4-like SITL.
# Build:  docker build -t pmrac-mav .
# Run the demo (closed-loop thesis scenario, baseline vs adaptive):
#         docker run --rm pmrac-mav
# Fly another job:  docker run --rm pmrac-mav pmrac-mav sim configs/scenarios/hover.toml
FROM python:3.11-slim
WORKDIR /opt/pmrac-mav
COPY pyproject.toml README.md ./
COPY pmrac_mav ./pmrac_mav
COPY sitl ./sitl
COPY configs ./configs
ENV PMRAC_CACHE_DIR=/opt/pmrac-mav/.numba-cache
# install, then fly one short simulation so the compiled kernels are cached in the image
RUN pip install --no-cache-dir . \
 && pmrac-mav sim configs/scenarios/hover.toml --duration 1 > /dev/null
CMD ["pmrac-mav", "compare", "configs/scenarios/thesis_rotor3_wind.toml"]
