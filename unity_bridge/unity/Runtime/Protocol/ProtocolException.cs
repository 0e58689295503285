using System;

namespace Comanip.Headset.Protocol
{
    /// <summary>
    /// A message that breaks the protocol. <see cref="Reason"/> is one of <see cref="RejectReasons"/>,
    /// so the headset counts rejects under the same names the Python side logs.
    /// </summary>
    public sealed class ProtocolException : Exception
    {
        public string Reason { get; private set; }

        public ProtocolException(string reason, string message) : base(message)
        {
            Reason = reason;
        }
    }
}
