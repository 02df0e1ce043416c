# rig.example.yaml: every setting of a rig, with its default. Only `driver` (and the arm's `port`) are
# required; delete what you do not change. `rig check --rig rig.yaml` connects to each device and reports.
# Mix real and simulated devices freely, e.g. a real arm with `camera: {driver: sim}` on the bench.
name: lab-rig

arm:
  driver: grbl                 # grbl | sim
  port: /dev/ttyUSB0           # any pyserial URL: /dev/ttyUSB0, spy:///dev/ttyUSB0, loop://, grblemu://?rate=60000
  baudrate: 115200
  azimuth:                     # controller = offset + units_per_degree * angle
    axis: X
    units_per_degree: 1.0      # set GRBL's $100 steps/unit so that one unit is one degree, or scale here
    offset: 0.0
    min_deg: -360.0            # soft limits in degrees: a move outside is an error, never clipped
    max_deg: 360.0
  elevation:
    axis: Y
    units_per_degree: 1.0
    offset: 0.0
    min_deg: 0.0
    max_deg: 90.0
  feed_rate: 3000.0            # controller units per minute (G1 F)
  home_on_connect: false       # $H after connecting (needs $22=1 on the controller)
  unlock_on_connect: true      # $X when the controller starts locked in Alarm
  completion: both             # sync (G4 P0.01) | poll ('?' until Idle at target) | both
  tolerance: 0.01              # controller units between target and reported position
  idle_reports: 2              # consecutive Idle reports needed when completion is poll
  poll_interval_s: 0.02
  settle_s: 0.5                # mechanical settle before imaging
  park: {azimuth: 0.0, elevation: 90.0}
  timeouts: {banner_s: 2.5, reply_s: 2.0, move_s: 120.0, home_s: 120.0}
  recovery:
    retries: 2                 # per step, after a serial timeout, lost reply, alarm or disconnect
    rehome: false              # true: home after recovering; false: unlock and verify the position

camera:
  driver: v4l2                 # v4l2 | sim
  device: /dev/video0          # path or index
  width: 1280                  # both or neither
  height: 720
  fourcc: YUYV                 # YUYV, GREY, Y16, Y10 (16-bit); MJPG is lossy
  fps: 30
  exposure_us: 33000           # manual exposure; a whole multiple of the projector's frame period
  exposure_unit_us: 100.0      # units of CAP_PROP_EXPOSURE (UVC: 100 us)
  gain: 0
  white_balance_k: 5000        # auto white balance and autofocus are always turned off
  # focus: 0
  buffer_size: 1
  discard: 2                   # frames discarded after each pattern change
  average: 1                   # frames averaged per capture
  on_mismatch: fail            # fail | warn when the driver clamps or ignores a setting
  read_retries: 3
  tolerance: 0.01              # relative, when reading settings back

projector:
  driver: framebuffer          # framebuffer | sim
  device: /dev/fb0
  # sysfs: /sys/class/graphics/fb0          # default: from the device name
  # geometry: {width: 1920, height: 1080, bits_per_pixel: 32, stride: 7680}   # override sysfs
  pixel_format: auto           # auto (BGRX) | rgb | bgr
  settle_frames: null          # camera frames of latency; null = measure at connect
