# docker compose up — the dashboard (API + UI) driving the bridge's simulated scanner, behind
# the `front` (nginx, deploy/nginx.conf.template: per-address limits, buffering; README §
# "The front"), the only service with published ports: the API on http://127.0.0.1:8000 and
# the dashboard on http://127.0.0.1:8080, through it.
# Set AFM_API_TOKEN and AFM_BRIDGE_TOKEN (≥ 16 characters; the bridge refuses to listen on
# 0.0.0.0 without it) in your shell or an .env file next to this file. Every other setting
# below has its default written out; README.md § Settings says what each one means.
services:
  bridge:
    build: .
    image: afmtune:latest
    command: ["afmtune", "bridge", "--host", "0.0.0.0", "--port", "7700", "--device", "sim"]
    environment:
      AFM_BRIDGE_TOKEN: ${AFM_BRIDGE_TOKEN:?set AFM_BRIDGE_TOKEN}
    expose:
      - "7700"
    healthcheck:
      # the bridge's status probe: answered before authentication with non-secret state;
      # it never takes control of the bridge and logs nothing there
      test: ["CMD", "afmtune", "bridge-status", "--host", "127.0.0.1", "--port", "7700", "--quiet"]
      interval: 15s
      timeout: 3s
      retries: 3
    networks: [afmtune]
    restart: unless-stopped

  dashboard:
    build: .
    image: afmtune:latest
    command: ["afmtune", "serve", "--host", "0.0.0.0", "--port", "8000", "--ui-port", "8080",
              "--scanner", "bridge://bridge:7700", "--data-dir", "/data"]
    environment:
      AFM_API_TOKEN: ${AFM_API_TOKEN:?set AFM_API_TOKEN}
      AFM_BRIDGE_TOKEN: ${AFM_BRIDGE_TOKEN:?set AFM_BRIDGE_TOKEN}
      AFM_ALLOWED_ORIGINS: ${AFM_ALLOWED_ORIGINS:-http://localhost:8080}
      # Host names the API answers to besides localhost/127.0.0.1/::1 and the container's own
      # IP (DNS-rebinding guard): the service name, for clients on the compose network
      AFM_ALLOWED_HOSTS: ${AFM_ALLOWED_HOSTS:-dashboard}
      # the data dir (runs, designs, users.json): where `docker compose exec dashboard
      # afmtune users add NAME --role observer|operator|admin` writes its users (then the API
      # and the dashboard ask every browser and script for a user's token; the dashboard
      # reads with AFM_API_TOKEN and sends each browser's changes with its user's token)
      AFM_DATA_DIR: /data
      # retention of runs (one per scan session, holding its frames)
      AFM_KEEP_RUNS: ${AFM_KEEP_RUNS:-1000}        # unnamed, unpinned runs kept
      AFM_KEEP_FRAMES: ${AFM_KEEP_FRAMES:-10000}   # frames in all runs (≈ 262 kB at 256 × 256)
      AFM_KEEP_BYTES: ${AFM_KEEP_BYTES:-2147483648}  # bytes of frame images in all runs (2 GiB)
      AFM_KEEP_PINNED: ${AFM_KEEP_PINNED:-200}     # runs that can be named or pinned
      AFM_MIN_FREE_MB: ${AFM_MIN_FREE_MB:-64}      # frames are not stored below this free space
      # after a lost bridge link, resume scanning (current settings, new frame) when it returns
      AFM_RESUME_AFTER_RECONNECT: ${AFM_RESUME_AFTER_RECONNECT:-true}
      # the control lock: an operator may take control after the holder made no write for
      # this long (an admin at once); the audit log keeps the newest entries
      AFM_CONTROL_TAKE_AFTER_S: ${AFM_CONTROL_TAKE_AFTER_S:-600}
      AFM_KEEP_AUDIT: ${AFM_KEEP_AUDIT:-10000}
      # open /api/v1/stream WebSockets per client address (beside the 256 HTTP connections)
      AFM_MAX_WEBSOCKETS_PER_ADDRESS: ${AFM_MAX_WEBSOCKETS_PER_ADDRESS:-32}
      # failed logins (refused tokens, the dashboard's form) per client address and per user
      # name within the window before 429 + Retry-After; a success resets them
      AFM_LOGIN_MAX_FAILURES: ${AFM_LOGIN_MAX_FAILURES:-5}
      AFM_LOGIN_WINDOW_S: ${AFM_LOGIN_WINDOW_S:-60}
      # the dashboard's session cookie gets Secure: auto = when served over HTTPS (a trusted
      # proxy's X-Forwarded-Proto: https), on, off
      AFM_COOKIE_SECURE: ${AFM_COOKIE_SECURE:-auto}
      # the one proxy whose X-Forwarded-For/-Proto are believed, and which the per-address
      # caps spare (they count the client it names instead): the front, at its fixed address
      # on the afmtune network below. Nothing else on that network is believed.
      AFM_TRUSTED_PROXIES: ${AFM_FRONT_ADDRESS:-172.29.77.10}
      # the gate adds the piezo's large-signal gain to the margin it requires: for a bridge
      # scanner when the model states its hysteresis (PUT /model, profile.hysteresis), else
      # 0 dB and the gate says so; 0 turns it off
      AFM_GATE_LARGE_SIGNAL: ${AFM_GATE_LARGE_SIGNAL:-1}
    # reached through the front only: no published ports (README § "The front" runs it bare)
    expose:
      - "8000"
      - "8080"
    networks: [afmtune]
    volumes:
      - afmtune-data:/data
    healthcheck:
      # readiness, not liveness: 503 while the bridge is down or the scanner is in fault.
      # A fault just after a passing probe fails the probes at ≤ 5, 10 and 15 s (a 503 is
      # immediate; a hung probe is cut at 3 s: ≤ 3 × (5 + 3) = 24 s), so the service is
      # unhealthy within 15–24 s (< 30 s); one passing probe makes it healthy again, ≤ 5 s
      # (+ 3 s) after the link returns (the server reconnects every 0.25 s): < 30 s.
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/api/v1/ready', timeout=3)"]
      interval: 5s
      timeout: 3s
      retries: 3
      start_period: 30s
    depends_on:
      bridge:
        condition: service_started
    restart: unless-stopped

  front:
    # the official nginx image, pinned; it renders /etc/nginx/templates/*.template with
    # envsubst at start (only variables matching NGINX_ENVSUBST_FILTER, so nginx's own $host,
    # $remote_addr … stay) into NGINX_ENVSUBST_OUTPUT_DIR: here the whole nginx.conf
    image: nginx:1.27-alpine
    environment:
      NGINX_ENVSUBST_FILTER: AFM_FRONT_
      NGINX_ENVSUBST_OUTPUT_DIR: /etc/nginx
      AFM_FRONT_UI_LISTEN: "8080"
      AFM_FRONT_API_LISTEN: "8000"
      AFM_FRONT_UI_UPSTREAM: dashboard:8080
      AFM_FRONT_API_UPSTREAM: dashboard:8000
    volumes:
      - ./deploy/nginx.conf.template:/etc/nginx/templates/nginx.conf.template:ro
    ports:
      - "127.0.0.1:8000:8000"
      - "127.0.0.1:8080:8080"
    networks:
      afmtune:
        # fixed: the dashboard trusts this address's forwarded headers (AFM_TRUSTED_PROXIES)
        ipv4_address: ${AFM_FRONT_ADDRESS:-172.29.77.10}
    healthcheck:
      # liveness through the front (nginx answers and reaches the API); the scanner's
      # readiness is the dashboard service's own check
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8000/api/v1/health"]
      interval: 10s
      timeout: 3s
      retries: 3
      start_period: 10s
    depends_on:
      dashboard:
        # started, not healthy: the dashboard's check is readiness (the scanner), and a
        # scanner fault must not take away the page that shows it (nginx answers 502
        # until the dashboard's ports answer, then proxies)
        condition: service_started
    restart: unless-stopped

networks:
  afmtune:
    ipam:
      config:
        # a fixed subnet, so that the front's address is fixed; change both (AFM_FRONT_SUBNET,
        # AFM_FRONT_ADDRESS) if it overlaps a network of this machine
        - subnet: ${AFM_FRONT_SUBNET:-172.29.77.0/24}

volumes:
  afmtune-data:
