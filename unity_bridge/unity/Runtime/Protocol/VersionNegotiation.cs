using System.Collections.Generic;
using System.Linq;

namespace Comanip.Headset.Protocol
{
    /// <summary>hello carries [min_version, max_version]; welcome answers the highest version both speak.</summary>
    public static class VersionNegotiation
    {
        /// <summary>The highest version in <paramref name="supported"/> within [min, max], or null (mirrors codec.negotiate_version).</summary>
        public static int? Negotiate(long minVersion, long maxVersion, IList<int> supported = null)
        {
            var common = (supported ?? ProtocolConstants.SupportedVersions).Where(v => minVersion <= v && v <= maxVersion).ToList();
            if (common.Count == 0)
                return null;
            return common.Max();
        }

        /// <summary>
        /// Null when a welcome can be used, else why not: refused by the server, or a version this
        /// client never offered.
        /// </summary>
        public static string CheckWelcome(WelcomeMsg welcome, IList<int> supported = null)
        {
            var ours = supported ?? ProtocolConstants.SupportedVersions;
            if (!welcome.Accepted)
                return "refused by " + welcome.ServerId + ": " + (welcome.Reason == "" ? "no reason given" : welcome.Reason);
            if (!welcome.Version.HasValue)
                return "server " + welcome.ServerId + " accepted but chose no version";
            if (!ours.Contains((int)welcome.Version.Value) || welcome.Version.Value > int.MaxValue)
                return "server " + welcome.ServerId + " chose version " + welcome.Version.Value + ", which this client does not speak";
            return null;
        }
    }
}
