"""Messages and transport, the layer between the model and the roles: the wire format, the key
scheme, the bus (in memory and over Zenoh), the embedded router and what every role process
shares at start-up."""
