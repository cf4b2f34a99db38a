// A node-opcua server as a PLC that asyncua did not write (tests/faults/test_node_opcua_server.py).
// Secure endpoints only (Basic256Sha256 SignAndEncrypt), its own PKI: a client certificate
// is trusted only when given with --trust; user "operator" with the password in
// APC_TEST_OPCUA_PASSWORD. Prints one JSON line when it listens; SIGTERM stops it.
//   node server.js --port 0 --pki DIR [--trust CLIENT.der]
const fs = require("fs");
const path = require("path");
const {
  OPCUAServer, MessageSecurityMode, SecurityPolicy, OPCUACertificateManager, Variant, DataType,
} = require("node-opcua");

function arg(name, dflt) {
  const i = process.argv.indexOf(name);
  return i > 0 ? process.argv[i + 1] : dflt;
}

async function main() {
  const pki = arg("--pki", path.join(__dirname, "pki"));
  const manager = new OPCUACertificateManager({
    rootFolder: path.join(pki, "server"),
    automaticallyAcceptUnknownCertificate: false,
  });
  await manager.initialize();
  const trust = arg("--trust");
  if (trust) await manager.trustCertificate(fs.readFileSync(trust));
  const server = new OPCUAServer({
    port: parseInt(arg("--port", "0"), 10),
    resourcePath: "/apc/quadtank",
    serverCertificateManager: manager,
    securityModes: [MessageSecurityMode.SignAndEncrypt],
    securityPolicies: [SecurityPolicy.Basic256Sha256],
    allowAnonymous: false,
    userManager: {
      isValidUser: (user, password) =>
        user === "operator" && password === process.env.APC_TEST_OPCUA_PASSWORD,
    },
    serverInfo: { applicationUri: "urn:apc-gateway:test:node-opcua" },
  });
  await server.initialize();
  const space = server.engine.addressSpace;
  const ns = space.registerNamespace("urn:apc-gateway:plant-emulator:quadtank");
  const tank = ns.addObject({ organizedBy: space.rootFolder.objects, browseName: "quadtank" });
  ns.addVariable({
    componentOf: tank, nodeId: "s=quadtank.y1", browseName: "y1", dataType: "Double",
    minimumSamplingInterval: 100,
    value: { get: () => new Variant({ dataType: DataType.Double, value: 5.48 }) },
  });
  await server.start();
  console.log(JSON.stringify({ port: server.endpoints[0].port, certificate: server.certificateFile }));
  process.on("SIGTERM", async () => { await server.shutdown(0); process.exit(0); });
}

main().catch((err) => { console.error(err); process.exit(1); });
