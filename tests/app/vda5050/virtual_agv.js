// A VDA 5050 2.0.0 vehicle nobody here wrote: vda-5050-lib's AgvController with its
// VirtualAgvAdapter, on the broker at BROKER, until it is killed.
// usage: node virtual_agv.js BROKER INTERFACE MANUFACTURER SERIAL X Y THETA MAP_ID
"use strict";
const { AgvController, VirtualAgvAdapter } = require("vda-5050-lib");

const [brokerUrl, interfaceName, manufacturer, serialNumber, x, y, theta, mapId] =
    process.argv.slice(2);
const controller = new AgvController(
    { manufacturer, serialNumber },
    { interfaceName, transport: { brokerUrl }, vdaVersion: "2.0.0" },
    { agvAdapterType: VirtualAgvAdapter, publishStateInterval: 1000 },
    {
        initialPosition: {
            mapId, x: Number(x), y: Number(y), theta: Number(theta), lastNodeId: "",
        },
        vehicleSpeed: 2.0,
    },
);
controller.start().then(
    () => console.log("virtual AGV %s online", serialNumber),
    (err) => { console.error("virtual AGV failed: %s", err); process.exit(1); },
);
