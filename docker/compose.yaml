# A zenohd router (eclipse/zenoh image) and the cell service as its client.
#   bash docker/make-secrets.sh          # writes docker/secrets/ (random passwords)
#   docker compose -f docker/compose.yaml up --build
# MES / pendant connect to tcp/<host>:7447 with their user/password, e.g.
#   cell state --connect tcp/<host>:7447 --user mes --password-file docker/secrets/mes.password
services:
  zenohd:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/zenohd.json5"]
    ports: ["7447:7447"]
    volumes:
      - ./zenohd.json5:/etc/zenoh/zenohd.json5:ro
    secrets: [zenoh_credentials]
    restart: unless-stopped
  cell:
    build: { context: .., dockerfile: docker/Dockerfile }
    depends_on: [zenohd]
    volumes:
      - cell-data:/data
    # cell_password: the service's principal on the router; zenoh_credentials: the keys it
    # verifies each request's signed proof with (cell/service/auth.py)
    secrets: [cell_password, zenoh_credentials]
    restart: unless-stopped
    stop_signal: SIGTERM
volumes:
  cell-data:
secrets:
  zenoh_credentials:
    file: ./secrets/credentials.txt
  cell_password:
    file: ./secrets/cell.password
