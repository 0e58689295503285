using System.Collections.Generic;

namespace Comanip.Headset.Protocol
{
    /// <summary>Protocol constants; the same numbers as protocols/codec.py.</summary>
    public static class ProtocolConstants
    {
        /// <summary>The protocol major version this package speaks best.</summary>
        public const int ProtocolVersion = 1;

        /// <summary>Largest accepted frame in bytes; also the sockets' MaxMsgSize so the transport drops bigger ones first.</summary>
        public const int MaxMessageBytes = 64 * 1024;

        /// <summary>Every protocol version this package can speak.</summary>
        public static readonly IList<int> SupportedVersions = new List<int> { 1 }.AsReadOnly();

        /// <summary>Link names as in the schemas' x-links.</summary>
        public const string StreamLink = "headset.stream";
        public const string RequestLink = "headset.requests";
    }

    /// <summary>Stable rejection codes, identical to the Python codec's ProtocolError.reason values.</summary>
    public static class RejectReasons
    {
        public const string Malformed = "malformed";
        public const string Oversized = "oversized";
        public const string UnknownType = "unknown_type";
        public const string WrongVersion = "wrong_version";
        public const string InvalidPayload = "invalid_payload";
        /// <summary>A number literal that overflows a double (<c>1e400</c>); the words NaN/Infinity are Malformed.</summary>
        public const string NonFinite = "non_finite";
        /// <summary>An integer literal outside int64, however many digits.</summary>
        public const string IntegerOutOfRange = "integer_out_of_range";
    }
}
