"""What two pheronet processes must agree on: mission config, geodesy, key expressions,
wire messages and MCAP recording schemas."""
