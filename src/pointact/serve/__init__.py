"""Websocket policy server on the openpi wire protocol."""
