# loopwatch-opcua: the loops one bridge reads from one OPC UA server (docs/opcua.md).
#
# Installed as /etc/loopwatch/bridge.yaml (loopwatch-opcua.service, compose.yaml's opcua
# service). The password is never in this file: it is read from the environment variable named
# by user.password_env (on a host: /etc/loopwatch/loopwatch.env, mode 0640, group loopwatch).
# An invalid file stops the bridge at start with exit code 2 and a message naming the field.
#
# The loop below is area1/fic101 of registry.example.yaml: same id, same samples key, and the
# registry's quality.liveliness (plant/area1/fic101/samples/alive) is the bridge's token.
name: dcs1
endpoint: opc.tcp://dcs1.plant.example:4840
security:
  policy: Basic256Sha256
  mode: SignAndEncrypt
  certificate: opcua/bridge.der        # relative to this file: /etc/loopwatch/opcua/bridge.der
  private_key: opcua/bridge.pem
user: {name: loopwatch, password_env: LOOPWATCH_OPCUA_PASSWORD}
loops:
  - id: area1/fic101
    samples: plant/area1/fic101/samples
    period: 1.0
    nodes: {y: "ns=2;s=FIC101.PV", u: "ns=2;s=FIC101.OP", r: "ns=2;s=FIC101.SP", mode: "ns=2;s=FIC101.MODE"}
    auto: [1, "AUTO", "CAS"]
# the verdicts back to the DCS, for its HMI (optional)
writeback:
  period: 5.0
  loops:
    area1/fic101: {state: "ns=2;s=FIC101.LW_STATE", severity: "ns=2;s=FIC101.LW_SEVERITY", alarms: "ns=2;s=FIC101.LW_ALARM"}
