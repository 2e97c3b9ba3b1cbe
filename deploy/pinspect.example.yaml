# pinspect device config (/etc/pinspect/pinspect.yaml). Every key but camera.source is optional;
# unknown keys are refused; errors name file:line: key. Check with: pinspect run --config FILE --validate-config
# Lengths in mm, angles in degrees, times in seconds unless the key says otherwise.

modbus:
  host: 127.0.0.1        # bind address: set the cell network interface's address (0.0.0.0 = every interface)
  port: 502              # 1..65535; 502 needs CAP_NET_BIND_SERVICE for a non-root service
  unit_id: 1             # the unit id answered (1..255); requests for other unit ids get no answer
  accept_unit_ids: [255] # also answered (255: the id the TCP guide asks of a device addressed by IP); [] = unit_id only
  write_allow:           # who may write (the PLC): addresses or networks; everyone else is refused or read-only
    - 127.0.0.1
    - ::1
    # - 192.168.10.5     # the PLC
  read_allow: []         # further hosts that may connect read-only (HMI, SCADA), e.g. [192.168.10.0/24]
  max_connections: 16    # at the limit a new connection closes the oldest unused one (read-only ones first)
  idle_timeout_s: 60     # a connection without a request for this long is closed
  # After changing host, write_allow or read_allow run deploy/install.sh again: it writes the unit's
  # IPAddressAllow= from them (pinspect.service.d/50-ip-filter.conf).
  word_order: big        # 32-bit values: big = high word first (TEST_F32 = 1.0 at 132 reads 0x3F80 0x0000)
  # rtu:                 # optional: the same registers on a serial line
  #   port: /dev/ttyUSB0
  #   baudrate: 19200
  #   parity: N          # N | E | O
  #   stopbits: 1
  #   unit_id: 1         # RTU address 1..247

camera:
  source: depthai        # depthai | replay (a simulated set's frame_NNNN.png) | folder (an image file or folder)
  path: ""               # replay / folder: where the images are (relative to this file's folder)
  loop: true             # replay / folder: start again after the last frame
  reconnect_initial_s: 1 # retry a missing camera after 1 s, doubling ...
  reconnect_max_s: 30    # ... up to 30 s
  depthai:
    device: ""           # device id or IP; empty = first found
    socket: CAM_A
    width: 1920          # px
    height: 1080         # px
    fps: 10
    focus: 130           # manual lens position 0..255 (leave out for continuous auto focus)
    exposure_us: 4000    # manual exposure (leave out for auto exposure)
    iso: 400             # sensor gain with manual exposure, 100..1600
    search_timeout_ms: 2000
  # id: cam0             # the camera_id a bundle's views name (default cam0)
# more_cameras:          # a second camera that sees the part at the same trigger (bundles built with --views 2
#   - id: cam1           # from a cell whose second pose names camera_id: cam1); same keys as camera
#     source: depthai
#     depthai: {device: "", socket: CAM_B}   # e.g. the other sensor of a stereo OAK

recipes:                 # the PLC's RECIPE number -> a part in the bundle store, or a bundle file
  - {number: 1, part: led5mm}        # its active version (pinspect bundle install / activate / rollback);
  - {number: 2, part: header_1x4, min_score: 0.9}   # an activation is taken before the next trigger, no restart;
                                                    # min_score: this recipe's minimum match score (default: the bundle's)
  # - {number: 3, bundle: /srv/pinspect/de9-2.pinb}   # a fixed file instead

bundles:                 # the store under state.dir/bundles
  trusted_keys: []       # ed25519 public keys, 64 hex digits each (pinspect-setup keygen); every bundle must be signed by one
  allow_unsigned: false  # true only in a lab: bundles without a signature are accepted (warned at start)
  keep_versions: 3       # installed versions kept per part (the active one always stays)
startup_recipe: 1        # loaded at start; 0 = none (the PLC loads one with RECIPE_LOAD)

timeouts:
  grab_s: 2.0            # trigger -> a frame exposed after the trigger
  inspect_s: 2.0         # frame -> result
  recipe_load_s: 30.0    # bundle read + inspector set-up

teach:                   # TEACH_REFERENCE stores the measured pose as the recipe's reference, unless it lies
  max_offset_mm: 1.0     # farther than this from the bundle's nominal grasp (in the finger plane) ...
  max_offset_deg: 2.0    # ... or turned more than this: then ERROR_CODE 12 and the old reference stays

heartbeat_ms: 250        # HEARTBEAT (103) +1 period

web:                     # the commissioning page and /metrics (Prometheus)
  enabled: true
  host: 127.0.0.1        # this box only (ssh -L 8080:127.0.0.1:8080 box); 0.0.0.0 for the cell network, whose
                         # viewers must also be in modbus.read_allow (the unit's IP filter lets only those in)
  port: 8080
  history: 50            # results listed on the page
  live_hz: 2             # live-view frames per second at most, all viewers together (only while idle)
  actions: false         # trigger / teach / recipe-load buttons; true needs a token
  token: ""              # >= 16 characters, sent as "Authorization: Bearer TOKEN"; keep this file 0600

state:
  dir: /var/lib/pinspect # teach references, status, last result, rejected parts
  keep_rejected: true    # keep each reject: frame (PNG), overlay (JPEG) and result (JSON) ...
  rejected_max_files: 200  # ... the newest 200 ...
  rejected_max_mb: 500     # ... and at most 500 MB
