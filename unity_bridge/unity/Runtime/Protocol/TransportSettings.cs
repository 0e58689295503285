using System;

namespace Comanip.Headset.Protocol
{
    /// <summary>
    /// Socket options every comanip link uses, the same numbers as protocols/transport.py
    /// (a Python test compares them), and the CURVE decision. Pure, so it is tested under mono;
    /// the NetMQ transport only copies these onto its sockets.
    /// </summary>
    public static class TransportSettings
    {
        /// <summary>ZMTP PING interval; with the timeout a frozen or unplugged peer is noticed within ~0.8 s.</summary>
        public const int HeartbeatIvlMs = 200;
        public const int HeartbeatTimeoutMs = 600;
        public const int HeartbeatTtlMs = 1000;
        /// <summary>MaxMsgSize sits above the codec's limit so an oversized frame is rejected and counted, not a silent disconnect.</summary>
        public const int TransportMaxBytes = 4 * ProtocolConstants.MaxMessageBytes;
        /// <summary>Large on purpose: a full receive pipe stops reading, misses PINGs and can crash libzmq on reconnect (libzmq#3937).</summary>
        public const int StreamReceiveHwm = 1000;
        public const int RequestHwm = 1000;
        public const int LingerMs = 0;
        public const int ReconnectIvlMs = 100;
        public const int ReconnectIvlMaxMs = 1000;

        /// <summary>Same rule as protocols.links.is_loopback_host.</summary>
        public static bool IsLoopback(string host)
        {
            return host == "127.0.0.1" || host == "localhost" || host == "::1" || host.StartsWith("127.", StringComparison.Ordinal);
        }

        public static string Url(string host, int port)
        {
            return "tcp://" + (host.Contains(":") ? "[" + host + "]" : host) + ":" + port;
        }
    }

    /// <summary>The CURVE keys a headset uses: its own pair and the server's public key, 32 bytes each.</summary>
    public sealed class CurveKeys
    {
        public byte[] ServerPublic { get; private set; }
        public byte[] ClientSecret { get; private set; }
        public byte[] ClientPublic { get; private set; }

        private CurveKeys(byte[] serverPublic, byte[] clientSecret, byte[] clientPublic)
        {
            ServerPublic = serverPublic;
            ClientSecret = clientSecret;
            ClientPublic = clientPublic;
        }

        /// <summary>
        /// The keys to use, or null for a plain connection. The server turns CURVE on whenever it
        /// binds off loopback, so no keys for a non-loopback host is a configuration error, reported
        /// here with what to set instead of a connection that silently never completes.
        /// </summary>
        public static CurveKeys Decide(string host, string serverPublicZ85, string clientSecretZ85, string clientPublicZ85)
        {
            bool any = !string.IsNullOrEmpty(serverPublicZ85) || !string.IsNullOrEmpty(clientSecretZ85) || !string.IsNullOrEmpty(clientPublicZ85);
            if (!any)
            {
                if (!TransportSettings.IsLoopback(host))
                    throw new ArgumentException("server host " + host + " is not loopback, so the server requires CURVE: set the server public key "
                                                + "and this headset's key pair (comanip keys headset-1; put its .key in the server's allow-list)");
                return null;
            }
            return new CurveKeys(
                Z85.DecodeCurveKey(serverPublicZ85, "server public key"),
                Z85.DecodeCurveKey(clientSecretZ85, "headset secret key"),
                Z85.DecodeCurveKey(clientPublicZ85, "headset public key"));
        }
    }
}
