# pmrac-mav: companion-computer P-MRAC flight controller + bundled PX4-like SITL.
#
# Build:  docker build -t pmrac-mav .
# Demo (closed-loop thesis scenario, baseline vs adaptive, no network):
#         docker run --rm pmrac-mav
# Other jobs (bundled configs by name; your own files with -v):
#         docker run --rm pmrac-mav pmrac-mav sim hover
#         docker run --rm pmrac-mav pmrac-mav fly hover --duration 10
#         docker run --rm -v "$PWD:/work" -w /work pmrac-mav pmrac-mav sim my_scenario.toml --plot figs
#         docker run --rm pmrac-mav pmrac-mav bench
#
# MAVLink ports (UDP, PX4 SITL conventions): 14550 ground station, 14540 offboard API
# (MAVSDK / `pmrac-mav run`), 18570 injection (`pmrac-mav inject`); DDS: 8888 (Micro XRCE-DDS agent).
# The SITL sends to 127.0.0.1 by default, so on Linux the simplest is the host's network:
#         docker run --rm --network host pmrac-mav pmrac-mav sitl
#   (QGroundControl / MAVProxy on the host see it on 14550, MAVSDK on 14540.)
# With port mapping instead, tell the SITL where the host is and publish the ports it listens on:
#         docker run --rm -p 18570:18570/udp --add-host=host.docker.internal:host-gateway pmrac-mav \
#             pmrac-mav sitl --connect udpout:host.docker.internal:14550 \
#                            --connect udpout:host.docker.internal:14540 --connect udpin:0.0.0.0:18570
# The companion against a real autopilot on a serial port:
#         docker run --rm --device /dev/ttyAMA0 --group-add dialout pmrac-mav \
#             pmrac-mav run --connect /dev/ttyAMA0:921600 --arm --offboard
FROM python:3.11-slim

# non-root user; dialout for serial ports passed in with --device
RUN useradd --create-home --uid 1000 --groups dialout pmrac

COPY pyproject.toml README.md /tmp/src/
COPY pmrac_mav /tmp/src/pmrac_mav
COPY sitl /tmp/src/sitl
# a plain (non-editable) install: vehicles, controllers and scenarios come from the package data
RUN pip install --no-cache-dir '/tmp/src[ulog]' && rm -rf /tmp/src

USER pmrac
WORKDIR /home/pmrac
ENV PMRAC_CACHE_DIR=/home/pmrac/.cache/pmrac-mav
# compile every kernel once, into the image: the in-process loop (all architectures), the SITL
# plant and sensors, the companion's step-by-step controller, and the benchmark's calls
RUN pmrac-mav compare thesis_rotor3_wind --duration 1 -q > /dev/null \
 && pmrac-mav fly hover --duration 2 > /dev/null \
 && pmrac-mav bench --calls 100 --reps 1 --no-mavlink --no-rotorpy -q > /dev/null

EXPOSE 14540/udp 14550/udp 18570/udp 8888/udp
CMD ["pmrac-mav", "compare", "thesis_rotor3_wind"]
